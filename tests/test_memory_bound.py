"""Long flights: the memory bound (EdgeConfig.max_voxels, map_radius_m). Evicted voxels are
dropped and become unknown, never free; what is kept answers as an unbounded map does."""

from __future__ import annotations

import numpy as np
import pytest

from nbx_edge.config import ConfigError, EdgeConfig
from nbx_edge.edge import UNKNOWN
from nbx_edge.frames import R_BODY_CAM_FORWARD, make_transform

from fault_helpers import SMALL, make_edge, small_depth

N = 8


def _flight():
    """Forward camera flying north 0.6 m per frame (NED): what it leaves behind is never seen again."""
    return [(small_depth(i), make_transform(R_BODY_CAM_FORWARD, [0.5 + 0.6 * i, 0.5, -1.5])) for i in range(N)]


@pytest.fixture(scope="module")
def twin():
    e = make_edge()
    for d, T in _flight():
        e.integrate(d, T, SMALL)
    return e


def _probes(seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-1.0, -1.5, -3.0], [0.6 * N + 3.0, 2.5, 0.0], (6000, 3))
    a = rng.uniform([0.0, -0.5, -2.0], [0.6 * N + 1.0, 1.5, -1.0], (400, 3))
    return pts, np.stack([a, a + rng.normal(0, 0.5, (400, 3))], 1)


def _sensor_net(e):
    return (e.config.network_from_map @ _flight()[-1][1])[:3, 3]


@pytest.mark.parametrize("bound", [{"max_voxels": 20}, {"map_radius_m": 2.0}])
def test_eviction_turns_dropped_voxels_unknown_and_keeps_the_rest(twin, tmp_path, bound):
    """The full map, then one eviction step: every answer is unchanged or unknown, never freer."""
    twin.save(tmp_path / "full.nbxmap")
    e = type(twin).load(tmp_path / "full.nbxmap", models=twin.nets)
    e.config.max_voxels = bound.get("max_voxels", 0)
    e.config.map_radius_m = bound.get("map_radius_m", 0.0)
    pts, segs = _probes()
    before_p, before = e.occupancy(pts)
    free_before = e.is_free_batch(segs, 0.1)
    dropped = e._evict(_sensor_net(e))
    assert dropped > 0 and e.stats()["voxels_evicted_total"] == dropped
    after_p, after = e.occupancy(pts)
    kept = after != UNKNOWN
    assert np.array_equal(after[kept], before[kept])
    assert np.array_equal(after_p[kept], before_p[kept])  # kept voxels: bit-identical answers
    assert np.count_nonzero((after == UNKNOWN) & (before != UNKNOWN)) > 0
    assert not np.any(e.is_free_batch(segs, 0.1) & ~free_before)  # never free where it was not
    n = e.stats()["voxels_allocated"]
    if "max_voxels" in bound:
        assert n <= bound["max_voxels"]
    else:
        from nbx_edge import geometry as geo

        m = e.map
        c = (geo.unpack_keys(m.slot_keys[: m.n_slots]) + 0.5) * e.config.voxel_size_m + e._origin
        assert np.linalg.norm(c - _sensor_net(e), axis=1).max() <= bound["map_radius_m"]


@pytest.mark.parametrize("kw,word", [({"max_voxels": -1}, "max_voxels"), ({"max_voxels": 2.5}, "max_voxels"),
                                     ({"map_radius_m": -1.0}, "map_radius_m"),
                                     ({"map_radius_m": float("nan")}, "map_radius_m")])
def test_bound_config_is_validated(kw, word):
    with pytest.raises(ConfigError, match=word):
        EdgeConfig(**kw)

