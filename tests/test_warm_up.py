"""Edge() compiles (or loads from numba's cache) every kernel that integration and the query API run:
the first frame and the first planner query do no JIT work (on a fresh install that took about 0.2 s
for the first is_free_batch alone)."""
import json
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import json, sys
    import numba, numpy as np
    from nbx_edge import Edge, EdgeConfig
    from nbx_edge.intrinsics import Intrinsics

    def signatures():
        out = {}
        for name, mod in list(sys.modules.items()):
            if name.startswith("nbx_edge"):
                for v in vars(mod).values():
                    if isinstance(v, numba.core.registry.CPUDispatcher):
                        out[f"{v.__module__}.{v.__name__}"] = len(v.signatures)
        return out

    edge = Edge(EdgeConfig(**json.loads(sys.argv[1])))
    before = signatures()
    K = Intrinsics(64, 48, 52.5, 52.5, 31.5, 23.5)
    T = np.eye(4)
    T[:3, 3] = [0.3, -0.2, 0.1]
    wall = np.full((48, 64), 1500, np.uint16)
    wall[:, :20] = 2300
    edge.integrate(wall, T, K)
    edge.integrate(wall.astype(np.float32) / 1000, T, K)
    pose = np.asfortranarray(T)                                 # strided views, as planners pass them
    pts = np.random.default_rng(0).uniform(-1, 1, (400, 3)) + [0, 0, 2]
    edge.integrate_points(pts, pose[:3, 3])
    edge.integrate_points(pts.astype(np.float32), pose[:3, 3])
    edge.flush()
    segs = np.asfortranarray(np.stack([pts[:8], pts[8:16]], 1))
    edge.is_free(segs[0], radius=0.2)
    edge.is_free_batch(segs, radius=0.2)
    edge.is_free_batch(segs, radius=0.0, unknown_is_free=True)
    edge.occupancy(pts[::3])
    edge.ray_ranges(pose[:3, 3], np.eye(3)[::-1], 4.0)
    edge.decode_points(pts[:5])
    edge.stats()
    after = signatures()
    print(json.dumps({k: [before.get(k, 0), n] for k, n in after.items()
                      if n != before.get(k, 0) and not k.startswith("nbx_edge.sim")}))
""")


@pytest.mark.parametrize("config", [{}, {"voxel_size_m": 0.5, "input_size_m": 0.7, "boundary_interpolation": True}],
                         ids=["cpu", "boundary"])
def test_no_kernel_compiles_after_construction(config):
    """A fresh interpreter (numba's per-process signatures start empty): nothing in nbx_edge gains a
    compiled signature after Edge() while frames of both depth types, points of both float types and every
    query (strided inputs included) run."""
    r = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(config)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    late = json.loads(r.stdout.strip().splitlines()[-1])
    assert late == {}, f"compiled after Edge(): {late}"
