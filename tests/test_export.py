"""Export round trip on a seeded random checkpoint (no ../shared needed) and the runtime's checks."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from nbx_edge import nets as rt
from tools.export import calib, nets_torch as nt
from tools.export.to_onnx import OPSET


@pytest.fixture(scope="module")
def fp32(random_models_dir):
    return rt.Nets.load(random_models_dir, "fp32")


@pytest.fixture(scope="module")
def int8(random_models_dir):
    return rt.Nets.load(random_models_dir, "int8")


@pytest.fixture(scope="module")
def frame():
    _, pts = next(calib.synthetic_frames(1, seed=7, n_points=8000))
    return calib.crops_of_frame(pts, max_crops=3)


def test_manifest_contents(random_models_dir):
    m = json.loads((random_models_dir / "manifest.json").read_text())
    assert m["format_version"] == rt.FORMAT_VERSION and m["opset"] == OPSET
    assert m["config"]["grid"] == 24 and m["config"]["latent_shape"] == [128, 6, 6, 6]
    assert m["config"]["voxel_size_m"] == 1.0 and m["config"]["input_size_m"] == 1.2
    assert m["config"]["tau_occ"] == 0.05
    for precision in ("fp32", "int8"):
        for g in rt.GRAPHS:
            name = m["graphs"][precision][g]
            assert (random_models_dir / name).is_file()
            assert m["files"][name]["sha256"] == rt.sha256_of(random_models_dir / name)
    assert {"encoder.int8.onnx", "fusion.int8.onnx", "decoder.int8.onnx"} <= m["files"].keys()
    agreement = m["int8"]["agreement"]
    assert 0.5 <= agreement["agreement_at_tau_occ"] <= 1 and agreement["n_queries"] > 0
    assert m["fp32_vs_torch_max_abs_logit"] < 1e-4


def test_fp32_export_matches_torch(fp32, frame):
    """The fixture exports random_backbone(0) / random_fusion(0): ORT fp32 == torch on a fresh frame."""
    (encoder, decoder), fusion = nt.random_backbone(0), nt.random_fusion(0)
    t = [torch.from_numpy(a) for a in (frame.points, frame.crop_index, frame.crop_lo, frame.crop_hi)]
    with torch.no_grad():
        lat_t = encoder(*t)
        fused_t = fusion(lat_t)
        q = rt.grid_queries(frame.voxel_lo, n=9).reshape(len(frame.crop_lo), -1, 3)
        logits_t = decoder(fused_t, t[2], t[3], torch.from_numpy(q)).numpy()
    lat = fp32.encode(frame.points, frame.crop_index, frame.crop_lo, frame.crop_hi)
    assert lat.shape == (len(frame.crop_lo), 128, 6, 6, 6) and lat.dtype == np.float32
    assert np.abs(lat - lat_t.numpy()).max() <= 5e-5 * max(1.0, np.abs(lat).max())
    fused = fp32.fuse(lat)
    grid = fp32.decode_grid(fused, frame.crop_lo, frame.crop_hi, frame.voxel_lo, n=9)
    assert grid.shape == (len(frame.crop_lo), 9, 9, 9)
    assert np.abs(grid.reshape(logits_t.shape) - logits_t).max() <= 1e-4


def test_decode_grid_equals_decode_points(fp32, frame):
    lat = fp32.fuse(fp32.encode(frame.points, frame.crop_index, frame.crop_lo, frame.crop_hi))
    grid = fp32.decode_grid(lat, frame.crop_lo, frame.crop_hi, frame.voxel_lo, size=1.0, n=25)
    q = rt.grid_queries(frame.voxel_lo, 1.0, 25)
    pts = fp32.decode_points(lat, frame.crop_lo, frame.crop_hi, q.reshape(len(q), -1, 3))
    np.testing.assert_array_equal(grid.reshape(len(q), -1), pts)
    # the grid is query_lo + k * size / n, indexed [kx, ky, kz]
    assert np.allclose(q[0, 3, 1, 2], frame.voxel_lo[0] + np.array([3, 1, 2]) / 25, atol=1e-6)


def test_int8_close_to_fp32(fp32, int8, frame):
    args = (frame.points, frame.crop_index, frame.crop_lo, frame.crop_hi)
    a = fp32.decode_grid(fp32.fuse(fp32.encode(*args)), frame.crop_lo, frame.crop_hi, frame.voxel_lo)
    b = int8.decode_grid(int8.fuse(int8.encode(*args)), frame.crop_lo, frame.crop_hi, frame.voxel_lo)
    err = np.abs(a - b)
    print(f"random fixture INT8 vs fp32: mean |err| {err.mean():.4f}, logit std {a.std():.4f}, "
          f"corr {np.corrcoef(a.ravel(), b.ravel())[0, 1]:.4f}")
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.95
    assert err.mean() < 0.3 * a.std()
    assert int8.precision == "int8" and int8.tau_occ == 0.05 and int8.grid == 24


def test_batched_encode_equals_single_crops(fp32, frame):
    lat = fp32.encode(frame.points, frame.crop_index, frame.crop_lo, frame.crop_hi)
    for b in range(len(frame.crop_lo)):
        m = frame.crop_index == b
        one = fp32.encode(frame.points[m], np.zeros(m.sum(), np.int64), frame.crop_lo[b:b + 1], frame.crop_hi[b:b + 1])
        assert np.abs(one[0] - lat[b]).max() <= 5e-5 * max(1.0, np.abs(lat[b]).max())


def test_empty_crop_encodes(fp32):
    lo = np.zeros((2, 3), np.float32)
    pts = np.full((5, 3), 0.6, np.float32)
    lat = fp32.encode(pts, np.zeros(5, np.int64), lo, lo + 1.2)      # crop 1 gets no points
    assert np.isfinite(lat).all() and lat.shape == (2, 128, 6, 6, 6)


def test_bad_inputs_raise_clear_errors(fp32):
    lo = np.zeros((1, 3), np.float32)
    hi = lo + 1.2
    pts = np.full((4, 3), 0.5, np.float32)
    ci = np.zeros(4, np.int64)
    with pytest.raises(ValueError, match="outside their crop"):
        fp32.encode(pts + np.float32([2.0, 0, 0]), ci, lo, hi)
    with pytest.raises(ValueError, match="crop_index out of range"):
        fp32.encode(pts, ci + 1, lo, hi)
    with pytest.raises(ValueError, match="points: expected shape"):
        fp32.encode(pts[:, :2], ci, lo, hi)
    with pytest.raises(ValueError, match="NaN"):
        fp32.encode(np.where(pts == pts, np.nan, pts).astype(np.float32), ci, lo, hi)
    with pytest.raises(ValueError, match="crop_index: expected an integer"):
        fp32.encode(pts, ci.astype(np.float32), lo, hi)
    with pytest.raises(ValueError, match="latent_mean: expected shape"):
        fp32.fuse(np.zeros((1, 64, 6, 6, 6), np.float32))
    with pytest.raises(ValueError, match="batch sizes differ"):
        fp32.decode_points(np.zeros((2, 128, 6, 6, 6), np.float32), lo, hi, np.zeros((1, 3, 3), np.float32))
    with pytest.raises(ValueError, match="precision"):
        rt.Nets.load(fp32.model_dir, "fp16")


def test_manifest_hash_mismatch_names_file(random_models_dir, tmp_path):
    d = tmp_path / "m"
    shutil.copytree(random_models_dir, d)
    expected = json.loads((d / "manifest.json").read_text())["files"]["decoder.int8.onnx"]["sha256"]
    with open(d / "decoder.int8.onnx", "r+b") as f:
        f.seek(100)
        byte = f.read(1)
        f.seek(100)
        f.write(bytes([byte[0] ^ 0xFF]))
    rt.Nets.load(d, "fp32")                    # the fp32 files are intact
    with pytest.raises(rt.ModelError, match=rf"decoder\.int8\.onnx: sha256 mismatch: manifest expects {expected}"):
        rt.Nets.load(d, "int8")
    (d / "fusion.onnx").unlink()
    with pytest.raises(rt.ModelError, match=r"fusion\.onnx missing"):
        rt.Nets.load(d, "fp32")
    (d / "manifest.json").unlink()
    with pytest.raises(rt.ModelError, match="manifest.json not found"):
        rt.Nets.load(d, "fp32")


def test_default_model_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("NBX_EDGE_MODELS", str(tmp_path))
    assert rt.default_model_dir() == tmp_path
    monkeypatch.delenv("NBX_EDGE_MODELS")
    assert rt.default_model_dir().parts[-2:] == ("models", "default")


def test_sample_volume_matches_grid_sample():
    g = torch.Generator().manual_seed(0)
    vol = torch.randn(2, 5, 24, 24, 24, generator=g)
    pn = torch.rand(2, 300, 3, generator=g) * 1.4 - 0.2        # includes points beyond the border
    pn[0, :3] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [1.0, 0.5, 0.0]])
    ref = nt.Decoder.sample_features(vol, pn).numpy()
    got = rt.sample_volume(vol.numpy(), pn.numpy())
    assert np.abs(ref - got).max() <= 1e-6


def test_cli_help():
    r = subprocess.run([sys.executable, "tools/export/to_onnx.py", "--help"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and "--backbone" in r.stdout and "--calib" in r.stdout


def test_pool_before_dequantize_keeps_values(random_models_dir):
    """Q -> DQ -> Relu -> MaxPool == Q -> MaxPool -> DQ -> Relu, and the exported INT8 encoder pools uint8."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    from tools.export.to_onnx import pool_before_dequantize

    inits = [numpy_helper.from_array(np.float32(0.05), "s"), numpy_helper.from_array(np.uint8(100), "zp")]
    nodes = [helper.make_node("QuantizeLinear", ["x", "s", "zp"], ["q"]),
             helper.make_node("DequantizeLinear", ["q", "s", "zp"], ["d"]),
             helper.make_node("Relu", ["d"], ["r"]),
             helper.make_node("MaxPool", ["r"], ["y"], kernel_shape=[2, 2, 2], strides=[2, 2, 2])]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 4, 4, 4])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 2, 2, 2])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    x = np.random.default_rng(0).normal(0, 3, (1, 3, 4, 4, 4)).astype(np.float32)
    run = lambda m: ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    before = run(model)
    assert pool_before_dequantize(model.graph) == 1
    onnx.checker.check_model(model)
    assert [n.op_type for n in model.graph.node] == ["QuantizeLinear", "MaxPool", "DequantizeLinear", "Relu"]
    np.testing.assert_array_equal(run(model), before)
    enc = onnx.load(str(random_models_dir / "encoder.int8.onnx")).graph
    producer = {o: n.op_type for n in enc.node for o in n.output}
    assert [producer[n.input[0]] for n in enc.node if n.op_type == "MaxPool"] == ["QuantizeLinear"]   # 12^3 -> 6^3


def test_incomplete_graph_set_is_refused_by_name(random_models_dir, tmp_path):
    """A folder exported before the PointNet split (no encoder_block graphs) fails with the missing names."""
    d = tmp_path / "m"
    shutil.copytree(random_models_dir, d)
    m = json.loads((d / "manifest.json").read_text())
    for p in m["graphs"]:
        del m["graphs"][p]["encoder_block2"]
    (d / "manifest.json").write_text(json.dumps(m))
    for p in ("int8", "fp32"):
        with pytest.raises(rt.ModelError, match=r"missing \['encoder_block2'\].*re-export"):
            rt.Nets.load(d, p)


def test_grid_and_point_paths_agree_on_bundled_models(frame):
    """decode_grid (position terms from the 3 n axis values) == decode_points (per point) on the trained
    models, both precisions: the same additions, so the same logits bit for bit."""
    for precision in ("int8", "fp32"):
        nets = rt.Nets.load(precision=precision)
        lat = nets.fuse(nets.encode(frame.points, frame.crop_index, frame.crop_lo, frame.crop_hi))
        grid = nets.decode_grid(lat, frame.crop_lo, frame.crop_hi, frame.voxel_lo, size=1.0, n=25)
        q = rt.grid_queries(frame.voxel_lo, 1.0, 25)
        np.testing.assert_array_equal(grid.reshape(len(q), -1),
                                      nets.decode_points(lat, frame.crop_lo, frame.crop_hi, q.reshape(len(q), -1, 3)))


def test_position_terms_match_torch_fc_p(fp32):
    """decoder_pos + the bias folded into fc_c[0]: position_terms(p) + fc_p.bias == fc_p(PE(p))."""
    (_, decoder), g = nt.random_backbone(0), torch.Generator().manual_seed(5)
    p = torch.rand(300, 3, generator=g) * 6 - 3
    with torch.no_grad():
        ref = decoder.fc_p(nt.positional_encoding(p)).numpy()
    got = fp32.position_terms(p.numpy()) + decoder.fc_p.bias.detach().numpy()
    assert np.abs(got - ref).max() <= 2e-5


def test_decoder_mlp_graph_matches_torch(fp32, random_models_dir):
    """decoder_mlp (every addition a Gemm's C input, the biases as weight rows of constant-1 columns) ==
    torch's decoder MLP on the pos-enc and the features."""
    import onnx

    (_, decoder), g = nt.random_backbone(0), torch.Generator().manual_seed(6)
    p = torch.rand(500, 3, generator=g) * 6 - 3
    feat = torch.randn(500, 32, generator=g)
    with torch.no_grad():
        ref = decoder.mlp(nt.positional_encoding(p), feat).numpy()
    feeds = {"position": fp32.position_terms(p.numpy()),
             "features": np.concatenate([feat.numpy(), np.ones((500, 1), np.float32)], 1)}
    got = fp32._s["decoder_mlp"].run(None, feeds)[0]
    assert np.abs(got - ref).max() <= 2e-5
    ops = {n.op_type for n in onnx.load(str(random_models_dir / "decoder_mlp.onnx")).graph.node}
    assert ops <= {"Gemm", "Relu", "Squeeze", "Constant"}, ops


def test_folder_with_32_column_decoder_mlp_still_decodes(fp32, random_models_dir, frame, tmp_path):
    """A folder exported before the constant-1 feature column (decoder_mlp features [K,32], fc_p's bias
    in fc_c[0]'s, plain Adds) decodes the same logits."""
    import onnx

    class OldMLP(torch.nn.Module):
        def __init__(self, dec):
            super().__init__()
            self.dec, self.b_p = dec, dec.fc_p.bias

        def forward(self, position, features):
            net = position + self.b_p
            for fc_c, block in zip(self.dec.fc_c, self.dec.blocks):
                net = block(net + fc_c(features))
            return self.dec.fc_out(torch.relu(net)).squeeze(-1)

    d = tmp_path / "m"
    shutil.copytree(random_models_dir, d)
    x = torch.zeros(4, 32)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")     # the TorchScript exporter's deprecation notices
        torch.onnx.export(OldMLP(nt.random_backbone(0)[1]).eval(), (x, x), str(d / "decoder_mlp.onnx"),
                          input_names=["position", "features"], output_names=["logits"], opset_version=OPSET,
                          dynamic_axes={"position": {0: "k"}, "features": {0: "k"}, "logits": {0: "k"}}, dynamo=False)
    assert onnx.load(str(d / "decoder_mlp.onnx")).graph.input[1].type.tensor_type.shape.dim[1].dim_value == 32
    m = json.loads((d / "manifest.json").read_text())
    m["files"]["decoder_mlp.onnx"]["sha256"] = rt.sha256_of(d / "decoder_mlp.onnx")
    (d / "manifest.json").write_text(json.dumps(m))
    old = rt.Nets.load(d, "fp32")
    lat = fp32.fuse(fp32.encode(frame.points, frame.crop_index, frame.crop_lo, frame.crop_hi))
    a = old.decode_grid(lat, frame.crop_lo, frame.crop_hi, frame.voxel_lo, n=9)
    b = fp32.decode_grid(lat, frame.crop_lo, frame.crop_hi, frame.voxel_lo, n=9)
    assert np.abs(a - b).max() <= 1e-5


def test_cheap_group_norms_match_torch():
    """The GroupNorm forms of the graphs that get INT8-quantized, and the channel-last sub-pixel decoder
    volume (both norm forms), against torch."""
    from tools.export.onnx_graphs import ChannelLastGroupNorm, DecoderVolumeGraph, FastGroupNorm, TwoPassGroupNorm

    g = torch.Generator().manual_seed(1)
    gn = torch.nn.GroupNorm(8, 32)
    with torch.no_grad():
        gn.weight.copy_(torch.randn(32, generator=g))
        gn.bias.copy_(torch.randn(32, generator=g))
        x = torch.relu(torch.randn(2, 32, 12, 12, 12, generator=g)) + 3.0      # mean >> std: one-pass variance
        ref = gn(x)
        assert (TwoPassGroupNorm(gn)(x) - ref).abs().max() <= 1e-5
        assert (FastGroupNorm(gn)(x) - ref).abs().max() <= 1e-4
        for exact in (True, False):
            y = ChannelLastGroupNorm(gn, exact)(x.permute(0, 2, 3, 4, 1)).permute(0, 4, 1, 2, 3)
            assert (y - ref).abs().max() <= (1e-5 if exact else 1e-4)
        _, decoder = nt.random_backbone(0)
        lat = torch.relu(torch.randn(2, 128, 6, 6, 6, generator=g))
        vol = decoder.feature_volume(lat)
        for exact in (True, False):
            got = DecoderVolumeGraph(decoder, exact)(lat).permute(0, 4, 1, 2, 3)
            assert (got - vol).abs().max() <= 1e-4 * vol.abs().max()


def test_int8_decoder_interleaves_uint8(random_models_dir):
    """The sub-pixel interleave of the INT8 decoder moves uint8 (its DequantizeLinear moved below it) and
    each up-stage's 3 border Slices are one Slice."""
    import onnx

    m = onnx.load(str(random_models_dir / "decoder.int8.onnx"))
    producer = {o: n for n in m.graph.node for o in n.output}
    interleaves = [n for n in m.graph.node if n.op_type == "Transpose"
                   and len(next(a for a in n.attribute if a.name == "perm").ints) == 8]
    assert len(interleaves) == 2
    for n in interleaves:
        src = producer[n.input[0]]
        while src.op_type in ("Reshape", "Transpose", "Slice"):
            src = producer[src.input[0]]
        assert src.op_type == "QuantizeLinear", src.op_type
    assert sum(n.op_type == "Slice" for n in m.graph.node) == 2


def test_folder_without_decoder_pos_is_refused(random_models_dir, tmp_path):
    """A folder exported before the separable position term (NCDHW decoder volume, points-input MLP)."""
    d = tmp_path / "m"
    shutil.copytree(random_models_dir, d)
    m = json.loads((d / "manifest.json").read_text())
    del m["graphs"]["fp32"]["decoder_pos"]
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(rt.ModelError, match=r"missing \['decoder_pos'\].*re-export"):
        rt.Nets.load(d, "fp32")


def test_folder_without_sparse_stage_graphs_is_refused(random_models_dir, tmp_path):
    """A folder exported before the sparse 24^3 stage (dense `encoder` on the 24^3 grid)."""
    d = tmp_path / "m"
    shutil.copytree(random_models_dir, d)
    m = json.loads((d / "manifest.json").read_text())
    for p in m["graphs"]:
        for g in rt.CONV24_GRAPHS:
            del m["graphs"][p][g]
    (d / "manifest.json").write_text(json.dumps(m))
    for p in ("int8", "fp32"):
        with pytest.raises(rt.ModelError, match=r"missing \['encoder_conv24_1', 'encoder_conv24_2'\].*re-export"):
            rt.Nets.load(d, p)


def test_folder_without_a_precision_names_what_it_has(random_models_dir, tmp_path):
    """An fp32-only export asked for INT8: the error says which precisions the folder has, not 're-export'."""
    d = tmp_path / "m"
    shutil.copytree(random_models_dir, d)
    m = json.loads((d / "manifest.json").read_text())
    del m["graphs"]["int8"]
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(rt.ModelError, match=r"no 'int8' graphs in this folder \(it has \['fp32'\]\)"):
        rt.Nets.load(d, "int8")
    assert rt.Nets.load(d, "fp32", verify=False).precision == "fp32"


def test_int8_fusion_keeps_a_trained_nets_residual(tmp_path):
    """A trained fusion net is its identity start (centre tap = I) plus small learned weights. Quantizing
    W itself rounds those to 0 (the INT8 net was the identity); the residual form keeps them."""
    import onnxruntime as ort

    from tools.export.onnx_graphs import FusionResidualGraph
    from tools.export.to_onnx import _export_fp32, _quantize_one
    from tools.train.train_fusion import identity_fusion

    torch.manual_seed(0)
    fusion = identity_fusion()
    with torch.no_grad():  # learned weights well below the INT8 step of the centre 1s (1/127)
        for conv in (fusion.conv3d0, fusion.conv3d1):
            conv.weight.add_(torch.randn_like(conv.weight) * 2e-4)
            conv.bias.add_(torch.randn_like(conv.bias) * 1e-2)
    (enc, dec) = nt.random_backbone(0)
    rng = np.random.default_rng(0)
    lat = [np.maximum(rng.normal(0.3, 0.5, (1, 128, 6, 6, 6)), 0).astype(np.float32) for _ in range(9)]
    x = lat[-1]
    with torch.no_grad():
        want = fusion(torch.from_numpy(x)).numpy()
        assert np.allclose(FusionResidualGraph(fusion)(torch.from_numpy(x)).numpy(), want, atol=1e-5)
    residual = want - x
    _export_fp32(enc, dec, fusion, tmp_path, exact_norm=False, only=["fusion"])
    _quantize_one(tmp_path / "fusion.onnx", tmp_path / "fusion.int8.onnx", "fusion",
                  [{"latent_mean": v} for v in lat[:-1]], progress=False)
    got = ort.InferenceSession(str(tmp_path / "fusion.int8.onnx"),
                               providers=["CPUExecutionProvider"]).run(None, {"latent_mean": x})[0]
    err = np.abs((got - x) - residual).mean() / np.abs(residual).mean()
    assert err < 0.1, f"INT8 fusion loses the residual: relative error {err:.3f}"
