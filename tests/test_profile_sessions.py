"""tools/profile_sessions.py: MAC counts from ONNX shape inference (against hand counts and the
runtime's own voxel counts) and the profile's JSON on a short simulated run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from tools.profile_sessions import count_macs, peak_gmac_per_s  # noqa: E402

FUSION_MACS_PER_VOXEL = 2 * 6 ** 3 * 128 * 128 * 27  # two 128->128 3^3 convs on the 6^3 latent


def _conv_matmul_model() -> onnx.ModelProto:
    """x [B,4,5,5,5] -> Conv 4->8 3^3 pad 1 -> Flatten [B,1000] -> MatMul [1000,16]."""
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.standard_normal((8, 4, 3, 3, 3)).astype(np.float32), "w")
    m = numpy_helper.from_array(rng.standard_normal((1000, 16)).astype(np.float32), "m")
    nodes = [helper.make_node("Conv", ["x", "w"], ["c"], pads=[1] * 6),
             helper.make_node("Flatten", ["c"], ["f"]),
             helper.make_node("MatMul", ["f", "m"], ["y"])]
    graph = helper.make_graph(nodes, "t", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 4, 5, 5, 5])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["B", 16])], [w, m])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_count_macs_matches_hand_count_at_the_given_batch():
    model = _conv_matmul_model()
    for b in (1, 3):
        assert count_macs(model, {"x": (b, 4, 5, 5, 5)}) == b * (8 * 125 * 4 * 27 + 1000 * 16)


def test_count_macs_of_the_bundled_int8_fusion():
    path = REPO / "models" / "default" / "fusion.int8.onnx"
    name = onnx.load(str(path)).graph.input[0].name
    assert count_macs(path, {name: (3, 128, 6, 6, 6)}) == 3 * FUSION_MACS_PER_VOXEL


def test_peak_gemm_rate_is_measured_and_rejects_unknown_precision():
    assert peak_gmac_per_s("fp32", m=256, k=128, n=64, repeats=2) > 0
    assert peak_gmac_per_s("int8", m=256, k=128, n=64, repeats=2) > 0
    with pytest.raises(ValueError, match="precision"):
        peak_gmac_per_s("fp16")


def test_profile_of_a_short_simulated_run():
    r = subprocess.run([sys.executable, str(REPO / "tools" / "profile_sessions.py"), "--data", "sim", "--frames", "2"],
                       capture_output=True, text=True, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    rows = out["sessions"]
    assert out["frames"] == 2 and out["voxels_decoded_per_frame"] > 0
    assert {"decoder_mlp.onnx", "fusion.int8.onnx", "encoder.int8.onnx"} <= set(rows)
    for p in ("int8", "fp32"):
        assert out["gmac_per_frame"][p] == pytest.approx(
            sum(s["gmac_per_frame"] for s in rows.values() if s["precision"] == p), abs=5e-3)
    # one fusion per decoded voxel: the MAC count agrees with the runtime's voxel count
    assert rows["fusion.int8.onnx"]["gmac_per_frame"] == pytest.approx(
        out["voxels_decoded_per_frame"] * FUSION_MACS_PER_VOXEL / 1e9, rel=1e-2)
    assert sum(s["cpu_ms_per_frame"] for s in rows.values()) == pytest.approx(out["ort_cpu_ms_per_frame"], abs=0.5)
    assert 0 < out["ort_cpu_ms_per_frame"] <= out["cpu_ms_per_frame"] + 1.0
    # the stages are parts of the profiled frames' integrate calls (not of the warm-up frame)
    assert sum(st["ms_per_frame_1thread"] for st in out["stages"].values()) <= out["wall_ms_per_frame"] + 0.5
    for stage, st in out["stages"].items():
        mine = [s for s in rows.values() if s["stage"] == stage]
        assert st["ort_cpu_ms_per_frame"] == pytest.approx(sum(s["cpu_ms_per_frame"] for s in mine), abs=0.5)
        assert st["floor_core_ms_per_frame"] >= st["other_ms_per_frame"] >= 0
    assert sum(s["stage"] == "encode" for s in rows.values()) >= 2 and rows["fusion.int8.onnx"]["stage"] == "decode"
    f = out["floor"]
    assert f["ceiling_fps_kernels_only"] >= f["ceiling_fps"] > 0 and f["kernel_core_ms_per_frame_at_peak"] > 0
    assert f["ceiling_encode_fps"] > 0 and f["ceiling_decode_voxels_per_s"] > 0
