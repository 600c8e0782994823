"""GroupNorm on uint8 codes (nbx_edge.code_norm) and the INT8 decoder cut at those norms
(tools/export/norm_split.py, Nets' decoder chain) against the whole graph."""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from nbx_edge import Edge, EdgeConfig
from nbx_edge import geometry as geo
from nbx_edge import nets as rt
from nbx_edge.bench import load_frames
from nbx_edge.code_norm import CodeNorm
from nbx_edge.neural_map import LOGIT_SCALE


def _spec(c=16, groups=4, seed=0):
    rng = np.random.default_rng(seed)
    return {"groups": groups, "weight": (1 + 0.3 * rng.standard_normal(c)).tolist(),
            "bias": (0.2 * rng.standard_normal(c)).tolist(), "eps_codes": 1e-3, "scale_out": 0.05,
            "zero_point_out": 20}


def _reference(codes, spec):
    """float64 GroupNorm of the codes (channels last), then uint8 quantization."""
    b, c, g = codes.shape[0], codes.shape[-1], spec["groups"]
    x = codes.astype(np.float64).reshape(b, -1, g, c // g)
    mean = x.mean(axis=(1, 3), keepdims=True)
    var = x.var(axis=(1, 3), keepdims=True)
    y = (x - mean) / np.sqrt(var + spec["eps_codes"])
    y = y.reshape(b, -1, c) * np.asarray(spec["weight"]) + np.asarray(spec["bias"])
    q = np.clip(np.rint(y / spec["scale_out"]) + spec["zero_point_out"], 0, 255)
    return q.astype(np.uint8).reshape(codes.shape)


def test_code_norm_matches_float64_reference():
    rng = np.random.default_rng(1)
    codes = rng.integers(0, 90, (3, 6, 5, 4, 16)).astype(np.uint8)
    codes[1] = 7                                   # a constant crop: variance 0, eps keeps it finite
    spec = _spec()
    got, want = CodeNorm.from_spec(spec)(codes), _reference(codes, spec)
    assert got.dtype == np.uint8 and got.shape == codes.shape
    diff = np.abs(got.astype(int) - want.astype(int))
    assert diff.max() <= 1 and np.mean(diff == 0) > 0.999, (diff.max(), np.mean(diff == 0))
    hot = CodeNorm.from_spec(dict(spec, scale_out=0.002))(codes)  # large outputs saturate at 0 and 255
    assert (hot == 255).any() and (hot == 0).any()
    assert np.array_equal(hot, _reference(codes, dict(spec, scale_out=0.002)))


def test_code_norm_workers_give_the_same_codes():
    codes = np.random.default_rng(2).integers(0, 255, (5, 4, 4, 4, 16)).astype(np.uint8)
    norm = CodeNorm.from_spec(_spec())
    with ThreadPoolExecutor(2) as pool:
        def run(work):
            for f in [pool.submit(work, i, 2) for i in range(2)]:
                f.result()
        assert np.array_equal(norm(codes, run), norm(codes))


def test_code_norm_refuses_bad_specs_and_inputs():
    with pytest.raises(ValueError, match="multiple of groups=3"):
        CodeNorm.from_spec(_spec(groups=3))
    with pytest.raises(ValueError, match="scale_out > 0"):
        CodeNorm.from_spec(dict(_spec(), scale_out=0.0))
    norm = CodeNorm.from_spec(_spec())
    with pytest.raises(ValueError, match=r"expected uint8 \[B,D,H,W,16\], got float32"):
        norm(np.zeros((1, 2, 2, 2, 16), np.float32))
    with pytest.raises(ValueError, match=r"got uint8 \(1, 2, 2, 2, 8\)"):
        norm(np.zeros((1, 2, 2, 2, 8), np.uint8))


def test_split_decoder_equals_whole_graph(random_models_dir):
    """The export cuts the INT8 decoder at its 3 code-fed norms; the parts with the numba norms give the
    whole graph's feature volumes but where a code sits at a rounding near-tie (exact statistics here,
    float32 sums of squares in onnxruntime, whose order depends on the CPU's vector width): here none
    on an AVX-512 Xeon, 34 in 1.3M codes on an AVX2 EPYC (2 per mille of the logits, by <= 0.008)."""
    m = json.loads((random_models_dir / "manifest.json").read_text())
    split = m["split_graphs"]["int8"]["decoder"]
    assert len(split["parts"]) == 4 and len(split["norms"]) == 3
    assert split["last_valid"] == "decoder.int8.part3.valid.onnx"
    for f in split["parts"] + [split["last_valid"]]:
        assert m["files"][f]["sha256"] == rt.sha256_of(random_models_dir / f)
    whole = rt.Nets.load(random_models_dir, "int8", split_norms=False)
    cut = rt.Nets.load(random_models_dir, "int8")
    assert whole._decoder_chain is None and cut._decoder_chain is not None
    rng = np.random.default_rng(3)
    z = (0.5 * rng.standard_normal((3, 128, 6, 6, 6))).astype(np.float32)
    a, b = whole.feature_volume(z), cut.feature_volume(z)
    assert np.mean(a != b) < 1e-4 and np.abs(a - b).max() <= 0.05 * np.abs(a).max()
    lo = np.zeros((3, 3), np.float32)
    la, lb = whole.decode_grid(z, lo, lo + 1.2, lo + 0.1, n=9), cut.decode_grid(z, lo, lo + 1.2, lo + 0.1, n=9)
    assert np.mean(la != lb) < 1e-2 and np.abs(la - lb).max() < 0.1
    assert rt.Nets.load(random_models_dir, "fp32")._decoder_chain is None     # fp32 has no split


def test_split_decoder_files_are_verified(random_models_dir, tmp_path):
    d = tmp_path / "m"
    shutil.copytree(random_models_dir, d)
    with open(d / "decoder.int8.part2.onnx", "r+b") as f:
        f.seek(50)
        byte = f.read(1)
        f.seek(50)
        f.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(rt.ModelError, match=r"decoder\.int8\.part2\.onnx: sha256 mismatch"):
        rt.Nets.load(d, "int8")
    rt.Nets.load(d, "int8", split_norms=False)          # the whole graph does not read the parts
    m = json.loads((d / "manifest.json").read_text())
    m["split_graphs"]["int8"]["decoder"]["norms"].pop()
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(rt.ModelError, match=r"split_graphs\.int8\.decoder must be \{parts: \[K\+1 files\]"):
        rt.Nets.load(d, "int8", verify=False)


def test_split_decoder_keeps_the_redwood_map(redwood_dir):
    """Bundled models, 12 real frames: the map decoded through the cut decoder has the whole graph's
    latents and (but for rounding near-ties) its logits and occupancy states."""
    _, kw, intr, frames = load_frames(str(redwood_dir), 12)
    edges = [Edge(EdgeConfig(**kw), models=rt.Nets.load(None, "int8", split_norms=s)) for s in (False, True)]
    for depth, T, _ in frames:
        for e in edges:
            e.integrate(depth, T, intr)
    a, b = (e._snapshot() for e in edges)
    assert np.array_equal(a["latent_sum"], b["latent_sum"])
    la, lb = a["logits"].astype(np.int32), b["logits"].astype(np.int32)
    assert np.mean(la != lb) < 0.05 and np.abs(la - lb).max() < 0.25 * LOGIT_SCALE
    # map-frame points along the last frame's rays, from free space to just behind the surface
    depth, T, _ = frames[-1]
    pix = geo.valid_pixels(depth, 1000.0, 0.1, 3.0)[::20]
    cam = geo.depth_points(depth, pix, 1000.0, intr.fx, intr.fy, intr.cx, intr.cy, np.eye(4))
    cam = cam * np.random.default_rng(0).uniform(0.3, 1.05, (len(cam), 1))
    pts = cam @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
    sa, sb = edges[0].occupancy(pts)[1], edges[1].occupancy(pts)[1]
    assert (sa == 1).mean() > 0.3 and (sa == 2).mean() > 0.01      # free and occupied both queried
    print(f"states: free {(sa == 1).mean():.3f}, occupied {(sa == 2).mean():.3f}, differing {np.mean(sa != sb):.2e}; "
          f"logits differing {np.mean(la != lb):.2e}")
    assert np.mean(sa != sb) < 1e-3


def test_cropped_decoder_volume_gives_the_same_logits(random_models_dir):
    """decode_grid on the CPU configuration's query grid (d_q = d_V) reads voxels 1..21 of the 24^3
    volume: the unpadded last part computes only those (same floats); a grid reaching the border
    (boundary interpolation's larger query volume) takes the full volume."""
    nets = rt.Nets.load(random_models_dir, "int8", crop_parallel=False)     # one chain: the batch sessions'
    parts, norms, valid = nets._decoder_chain
    assert valid is not None
    rng = np.random.default_rng(5)
    z = (0.5 * rng.standard_normal((3, 128, 6, 6, 6))).astype(np.float32)
    lo = rng.uniform(-4, 4, (3, 3)).astype(np.float32)
    hi = lo + np.float32(1.2)
    assert rt._grid_box(rt.grid_axes(lo + np.float32(0.1), 1.0, 25), lo, hi - lo, 24) == (1, 21)
    assert rt._grid_box(rt.grid_axes(lo + np.float32(0.05), 1.1, 28), lo, hi - lo, 24)[0] == 0
    got = {}
    for name, chain in (("cropped", (parts, norms, valid)), ("full", (parts, norms, None))):
        nets._decoder_chain = chain
        got[name] = (nets.decode_grid(z, lo, hi, lo + np.float32(0.1)),
                     nets.decode_grid(z, lo, hi, lo + np.float32(0.05), size=1.1, n=28))
    assert np.array_equal(got["cropped"][0], got["full"][0])
    assert np.array_equal(got["cropped"][1], got["full"][1])
    nets._decoder_chain = (parts, norms, valid)
    volume, off = nets._volume_cl(z, (1, 21))
    assert volume.shape == (3, 21, 21, 21, 32) and off == 1
    assert nets._volume_cl(z, (0, 22))[0].shape == (3, 24, 24, 24, 32)
