"""`nbx-edge eval` end to end: --quick on a short simulated flight (random-weight models: the nbx
geometry is meaningless, this proves the pipeline), a Redwood TSDF run with the cached reference,
and clear errors for bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

CLI = "from nbx_edge.cli import app; app()"
ROW_KEYS = {"method", "sigma_t", "accuracy_m", "completeness_m", "recall", "recall_no_floor", "false_free_rate",
            "false_blocked_rate", "seconds_per_frame", "safety_by_radius"}


def nbx_edge(*args, timeout=600):
    return subprocess.run([sys.executable, "-c", CLI, "eval", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def test_quick_on_simulated_flight(tmp_path, random_models_dir):
    out = tmp_path / "sim"
    r = nbx_edge("--sim", 0, "--quick", "--frames", 6, "--methods", "tsdf4,nbx", "--models", random_models_dir,
                 "--samples", 20000, "--segments", 100, "--quiet", "--out", out)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = json.loads((out / "results.json").read_text())
    assert [(x["method"], x["sigma_t"]) for x in rows] == [("tsdf4", 0.0), ("nbx", 0.0), ("tsdf4", 0.075), ("nbx", 0.075)]
    for x in rows:
        assert ROW_KEYS <= set(x) and x["frames"] == 6 and x["seconds_per_frame"] > 0
        assert set(x["safety_by_radius"]) == {"0", "0.2", "0.4"}
    tsdf0, tsdf75 = rows[0], rows[2]
    assert tsdf0["accuracy_m"] < 0.02 and tsdf0["recall"] > 0.6          # exact sim GT, clean poses, 6 frames
    assert tsdf75["recall"] < tsdf0["recall"]                              # pose noise erodes the TSDF
    assert tsdf0["false_free_rate"] < 0.1
    for x in rows:  # what a map claims about space no ray reached, and thin obstacles (a sim: exact geometry)
        assert x["hidden_segments"] > 0 and 0.0 <= x["hidden_free_share"] <= 1.0
        assert x["thin_pieces"] is None or 0.0 <= x["thin_blocked_share"] <= 1.0
    table = (out / "table.md").read_text()
    assert "Left: TSDF (0.04 m). Right: nbx-edge (1 m)." in table and "| 0.075 |" in table
    assert "## Unobserved space and thin structure (radius 0)" in table
    for png in ("recall_vs_sigma.png", "safety_vs_sigma.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"


def test_redwood_tsdf_and_reference_cache(tmp_path, redwood_dir):
    out = tmp_path / "redwood"
    args = ("--data", redwood_dir, "--frames", 8, "--noise", "0,0.05", "--methods", "tsdf4", "--samples", 20000,
            "--segments", 100, "--quiet", "--out", out)
    r = nbx_edge(*args)
    assert r.returncode == 0, r.stderr[-3000:]
    cached = list((out / "cache").glob("reference_*.npz"))
    assert len(cached) == 1
    rows = json.loads((out / "results.json").read_text())
    assert [x["sigma_t"] for x in rows] == [0.0, 0.05]
    assert rows[0]["recall"] > 0.9 and rows[1]["recall"] < rows[0]["recall"]
    mtime = cached[0].stat().st_mtime_ns
    assert nbx_edge(*args).returncode == 0 and cached[0].stat().st_mtime_ns == mtime  # reused, not rebuilt


def test_redwood_segment_from_a_start_frame(redwood_dir):
    from nbx_edge.eval.sequences import redwood_sequence

    whole, part = redwood_sequence(redwood_dir, 6), redwood_sequence(redwood_dir, 3, start=3)
    assert part.frame_ids == whole.frame_ids[3:] and np.array_equal(part.T_world_cam, whole.T_world_cam[3:])
    assert np.array_equal(part.depth_mm[0], whole.depth_mm[3])
    with pytest.raises(ValueError, match="start frame 100000 is outside"):
        redwood_sequence(redwood_dir, 3, start=100000)


@pytest.mark.parametrize("args, message", [
    (("--sim", 0, "--data", "x"), "exactly one of --data"),
    (("--data", "/nonexistent/redwood"), "not a directory"),
    (("--sim", 0, "--methods", "voxblox"), "unknown method"),
    (("--sim", 0, "--noise", "0,-1"), "noise levels"),
    (("--sim", 0, "--methods", "nbx", "--tau-occ", "1.5"), "tau_occ"),
    (("--sim", 0, "--methods", "nbx", "--update-threshold", "1.5"), "voxel_update_threshold"),
    (("--sim", 0, "--methods", "nbx", "--unobserved-weight", "0"), "latent_unobserved_weight"),
    (("--sim", 0, "--start", 5), "--start applies to --data"),
    (("--sim", 0, "--methods", "nbx", "--tau-occ", "0.5,"), "--tau-occ takes comma-separated numbers"),
    (("--sim", 0, "--noise", "0,x"), "--noise takes comma-separated numbers"),
])
def test_bad_input_is_named(tmp_path, args, message):
    r = nbx_edge(*args, "--out", tmp_path / "o")
    assert r.returncode == 2 and message in r.stderr


def test_tau_sweep_scores_one_map_at_each_threshold(tmp_path, random_models_dir):
    """--tau-occ 0.3,0.7 scores the same nbx map at both thresholds; the 0.7 row equals a run at 0.7 alone."""
    from nbx_edge.eval.harness import EvalConfig, run_eval

    common = dict(sim_seed=0, n_frames=4, noise_m=(0.0,), methods=("tsdf4", "nbx"), n_samples=20000, n_segments=100,
                  progress=False, method_options={"models_dir": str(random_models_dir),
                                                  "edge_overrides": {"inference_threads": 1}})
    rows = run_eval(EvalConfig(out_dir=str(tmp_path / "sweep"), tau_occ=(0.3, 0.7), **common))
    assert [(r["method"], r["tau_occ"]) for r in rows] == [("tsdf4", None), ("nbx@0.3", 0.3), ("nbx@0.7", 0.7)]
    assert rows[1]["seconds_per_frame"] == rows[2]["seconds_per_frame"]  # one map, integrated once
    assert rows[1]["mesh_faces"] != rows[2]["mesh_faces"]
    one = run_eval(EvalConfig(out_dir=str(tmp_path / "one"), tau_occ=(0.7,), **common))
    assert [(r["method"], r["tau_occ"]) for r in one] == [("tsdf4", None), ("nbx", 0.7)]
    keys = ("recall", "accuracy_m", "false_free_rate", "false_blocked_rate", "mesh_faces", "safety_by_radius")
    assert {k: one[1][k] for k in keys} == {k: rows[2][k] for k in keys}
    assert "recall_loss" not in rows[0]  # the TSDF has no P_occ to break its misses down by
    for r in rows[1:]:  # the same map, split at each row's threshold
        assert sum(r["recall_loss"].values()) == pytest.approx(1.0 - r["recall"], abs=1e-9)
    table = (tmp_path / "sweep" / "table.md").read_text()
    assert "## Where recall is lost" in table and "| nbx-edge (1 m), tau 0.7 | 0.000 |" in table
    for tau in (0.3, 0.7):  # one paired section per threshold, each against the TSDF
        assert f"## Left: TSDF (0.04 m). Right: nbx-edge (1 m), tau {tau}." in table
