"""The ORT runtime (nbx_edge.nets) on the fp32 / INT8 exports of the golden checkpoints vs the golden vectors."""

from __future__ import annotations

import numpy as np
import pytest

from nbx_edge import nets as rt

CROPS = (0, 1, 2)


def _maxerr(a, b) -> float:
    return float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max())


@pytest.fixture(scope="module")
def fp32(golden_models_dir):
    return rt.Nets.load(golden_models_dir, "fp32")


def _frames(golden, j):
    return [k for k in range(3) if golden[f"c{j}_encoded_in_frames"][k]]


def test_encode_matches_golden_latents(fp32, golden):
    for j in CROPS:
        vol = golden[f"c{j}_input_vol"]
        for k in _frames(golden, j):
            p = golden[f"c{j}_f{k}_points"]
            lat = fp32.encode(p, np.zeros(len(p), np.int64), vol[0:1], vol[1:2])
            assert _maxerr(lat[0], golden[f"c{j}_f{k}_latent"]) <= 5e-5


def test_batched_encode_and_latent_sum(fp32, golden):
    """All chosen crops of frame 2 in one call, points interleaved; the sums over frames."""
    pts, idx = [], []
    for b, j in enumerate(CROPS):
        pts.append(golden[f"c{j}_f2_points"]), idx.append(np.full(len(pts[-1]), b))
    p, i = np.concatenate(pts), np.concatenate(idx)
    perm = np.random.default_rng(0).permutation(len(p))
    lo = np.stack([golden[f"c{j}_input_vol"][0] for j in CROPS])
    hi = np.stack([golden[f"c{j}_input_vol"][1] for j in CROPS])
    lat = fp32.encode(p[perm], i[perm], lo, hi)
    for b, j in enumerate(CROPS):
        assert _maxerr(lat[b], golden[f"c{j}_f2_latent"]) <= 5e-5
    for j in CROPS:
        total = sum(fp32.encode(golden[f"c{j}_f{k}_points"], np.zeros(len(golden[f"c{j}_f{k}_points"]), np.int64),
                                golden[f"c{j}_input_vol"][0:1], golden[f"c{j}_input_vol"][1:2])
                    for k in _frames(golden, j))
        assert _maxerr(total[0], golden[f"c{j}_latent_sum"]) <= 1e-4


def test_fuse_and_decode_match_golden(fp32, golden):
    lo = np.stack([golden[f"c{j}_input_vol"][0] for j in CROPS])
    hi = np.stack([golden[f"c{j}_input_vol"][1] for j in CROPS])
    mean = np.stack([golden[f"c{j}_latent_sum"] / np.float32(golden[f"c{j}_count"]) for j in CROPS])
    fused = fp32.fuse(mean)
    qlo = np.stack([golden[f"c{j}_query_vol"][0] for j in CROPS])
    grid = fp32.decode_grid(fused, lo, hi, qlo, size=1.0, n=25)
    rq = np.stack([golden[f"c{j}_rand_query"] for j in CROPS])
    rand = fp32.decode_points(fused, lo, hi, rq)
    for b, j in enumerate(CROPS):
        assert _maxerr(fused[b], golden[f"c{j}_latent_fused"]) <= 5e-5
        np.testing.assert_array_equal(rt.grid_queries(qlo[b:b + 1])[0].reshape(-1, 3), golden[f"c{j}_query_grid"])
        assert _maxerr(grid[b].ravel(), golden[f"c{j}_logits_grid"]) <= 1e-4
        assert _maxerr(grid[b], golden[f"c{j}_value_grid_25"]) <= 1e-4
        assert _maxerr(rand[b], golden[f"c{j}_rand_logits"]) <= 1e-4


def test_feature_volume_and_sampling_match_golden(fp32, golden):
    for j in CROPS:
        vol = fp32.feature_volume(golden[f"c{j}_latent_fused"][None])
        assert _maxerr(vol[0], golden[f"c{j}_decoded_grid"]) <= 2e-5
        feat = rt.sample_volume(golden[f"c{j}_decoded_grid"][None], golden[f"c{j}_rand_query_pnorm"][None])
        assert _maxerr(feat[0], golden[f"c{j}_rand_sampled_feat"]) <= 3e-6


@pytest.fixture(scope="module")
def golden_int8_dir(golden_dir, golden, tmp_path_factory):
    """INT8 export of the golden checkpoints, calibrated on the golden frames' real Redwood crops
    (the crops' own points; frames 0 and 1 calibrate, frame 2 is held out)."""
    from tools.export import calib
    from tools.export.to_onnx import export_models

    frames = [calib.crops_of_frame(golden[f"f{k}_points_world"]) for k in range(3)]
    out = tmp_path_factory.mktemp("golden_int8")
    export_models(golden_dir / "backbone_random.pt", golden_dir / "fusion_random.pt", out,
                  frames=("golden frames 0, 30, 60", frames), calib_frames=2, eval_frames=1, progress=False)
    return out


def test_int8_agreement_on_golden_crops(fp32, golden_int8_dir, golden):
    """Occupancy decisions of INT8 vs fp32 at tau_occ on the golden crops' 25^3 grids (>= 97%).
    With random weights every logit is above logit(tau_occ) = -2.94, so the p = 0.5 threshold is
    checked as well (the decision boundary random logits actually straddle; random weights quantize
    worse than trained ones, see the report)."""
    int8 = rt.Nets.load(golden_int8_dir, "int8")
    lo = np.stack([golden[f"c{j}_input_vol"][0] for j in CROPS])
    hi = np.stack([golden[f"c{j}_input_vol"][1] for j in CROPS])
    qlo = np.stack([golden[f"c{j}_query_vol"][0] for j in CROPS])
    out = {}
    for name, nets in (("fp32", fp32), ("int8", int8)):
        total = 0
        lat_sum = []
        for j in CROPS:
            s = 0
            for k in _frames(golden, j):
                p = golden[f"c{j}_f{k}_points"]
                s = s + nets.encode(p, np.zeros(len(p), np.int64), lo[j:j + 1], hi[j:j + 1])
            lat_sum.append(s[0] / np.float32(len(_frames(golden, j))))
        total = nets.decode_grid(nets.fuse(np.stack(lat_sum)), lo, hi, qlo)
        out[name] = total.ravel()
    thr = np.log(int8.tau_occ / (1 - int8.tau_occ))
    agree_tau = np.mean((out["fp32"] >= thr) == (out["int8"] >= thr))
    agree_half = np.mean((out["fp32"] >= 0) == (out["int8"] >= 0))
    print(f"INT8 vs fp32 on golden crops: agreement at tau_occ {agree_tau:.4f}, at p=0.5 {agree_half:.4f}, "
          f"max |logit err| {np.abs(out['fp32'] - out['int8']).max():.4f}")
    assert agree_tau >= 0.97
    assert agree_half >= 0.90


def test_batched_frame_encode_is_deterministic(golden_models_dir, golden_dir, golden):
    """A whole real frame (all its crops, many points per pooling cell) at 2 intra-op threads: every
    run equals torch's batched encoder (which reproduces the reference batch exactly). Guards against
    racy scatter reductions (ORT's ScatterND max/add races on duplicate indices)."""
    import torch

    from tools.export import calib, nets_torch as nt

    fc = calib.crops_of_frame(golden["f2_points_world"])
    encoder, _ = nt.load_backbone(golden_dir / "backbone_random.pt")
    with torch.no_grad():
        ref = encoder(*(torch.from_numpy(a) for a in (fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi))).numpy()
    nets = rt.Nets.load(golden_models_dir, "fp32", threads=2)
    for _ in range(8):
        lat = nets.encode(fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi)
        assert _maxerr(lat, ref) <= 5e-5
