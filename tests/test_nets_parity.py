"""The torch nets (tools/export/nets_torch.py) against the reference implementation's golden vectors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tools.export import nets_torch as nt

CROPS = (0, 1, 2)


def _maxerr(a, b) -> float:
    return float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max())


@pytest.fixture(scope="module")
def nets(golden_dir):
    encoder, decoder = nt.load_backbone(golden_dir / "backbone_random.pt")
    fusion = nt.load_fusion(golden_dir / "fusion_random.pt")
    return encoder, decoder, fusion


def _crop_frames(golden, j):
    return [k for k in range(3) if golden[f"c{j}_encoded_in_frames"][k]]


def _bounds(golden, j):
    vol = torch.from_numpy(golden[f"c{j}_input_vol"])
    return vol[0:1], vol[1:2]


@pytest.mark.parametrize("j", CROPS)
@torch.no_grad()
def test_encoder_matches_golden(nets, golden, j):
    encoder = nets[0]
    lo, hi = _bounds(golden, j)
    for k in _crop_frames(golden, j):
        g = {name: golden[f"c{j}_f{k}_{name}"] for name in
             ("points", "pnorm", "index", "pe", "point_feat", "fea_grid", "latent")}
        p = torch.from_numpy(g["points"])
        pn = nt.normalize_coord(p, lo[0], hi[0])
        cells = nt.cell_index(pn)
        pe = nt.positional_encoding(p)
        feat = encoder.point_features(pe, cells, nt.POOL_STRIDE)
        grid = encoder.feature_grid(feat, cells, 1)[0]
        latent = encoder(p, torch.zeros(len(p), dtype=torch.long), lo, hi)[0]
        assert _maxerr(pn, g["pnorm"]) <= 1e-6
        np.testing.assert_array_equal(cells.numpy(), g["index"])
        assert _maxerr(pe, g["pe"]) <= 1e-6
        assert _maxerr(feat, g["point_feat"]) <= 1e-5
        assert _maxerr(grid, g["fea_grid"]) <= 1e-6
        # the reference batches all crops of a frame; one crop alone differs by ~2e-5 (values reach +-15)
        assert _maxerr(latent, g["latent"]) <= 5e-5


@torch.no_grad()
def test_latent_sum_and_fusion(nets, golden):
    encoder, _, fusion = nets
    for j in CROPS:
        lo, hi = _bounds(golden, j)
        total = 0
        for k in _crop_frames(golden, j):
            p = torch.from_numpy(golden[f"c{j}_f{k}_points"])
            total = total + encoder(p, torch.zeros(len(p), dtype=torch.long), lo, hi)
        assert _maxerr(total[0], golden[f"c{j}_latent_sum"]) <= 1e-4
        assert len(_crop_frames(golden, j)) == golden[f"c{j}_count"]
        mean = torch.from_numpy(golden[f"c{j}_latent_sum"])[None] / float(golden[f"c{j}_count"])
        # the golden machine's conv kernels gave the golden values exactly; another CPU's sum order
        # over the 3456 terms of a tap differs by a few ulps (values reach +-44: ulp 3.8e-6)
        assert _maxerr(fusion(mean)[0], golden[f"c{j}_latent_fused"]) <= 5e-5


@pytest.mark.parametrize("j", CROPS)
@torch.no_grad()
def test_decoder_matches_golden(nets, golden, j):
    decoder = nets[1]
    lo, hi = _bounds(golden, j)
    fused = torch.from_numpy(golden[f"c{j}_latent_fused"])[None]
    volume = decoder.feature_volume(fused)
    assert _maxerr(volume[0], golden[f"c{j}_decoded_grid"]) <= 1e-5

    grid_q = torch.from_numpy(golden[f"c{j}_query_grid"])[None]
    logits = decoder(fused, lo, hi, grid_q)[0]
    assert _maxerr(logits, golden[f"c{j}_logits_grid"]) <= 1e-5
    assert _maxerr(logits.reshape(25, 25, 25), golden[f"c{j}_value_grid_25"]) <= 1e-5

    rq = torch.from_numpy(golden[f"c{j}_rand_query"])[None]
    pn = nt.normalize_coord(rq, lo[:, None], hi[:, None])
    assert _maxerr(pn[0], golden[f"c{j}_rand_query_pnorm"]) <= 1e-6
    feat = decoder.sample_features(torch.from_numpy(golden[f"c{j}_decoded_grid"])[None], pn)
    assert _maxerr(feat[0], golden[f"c{j}_rand_sampled_feat"]) <= 1e-5
    assert _maxerr(decoder(fused, lo, hi, rq)[0], golden[f"c{j}_rand_logits"]) <= 1e-5


@torch.no_grad()
def test_batched_encoder_equals_per_crop(nets, golden):
    """Points of several crops in one call (global cell index) give each crop's own latent."""
    encoder = nets[0]
    pts, idx, los, his, singles = [], [], [], [], []
    for b, j in enumerate(CROPS):
        k = _crop_frames(golden, j)[-1]
        p = torch.from_numpy(golden[f"c{j}_f{k}_points"])
        lo, hi = _bounds(golden, j)
        pts.append(p), idx.append(torch.full((len(p),), b)), los.append(lo), his.append(hi)
        singles.append(encoder(p, torch.zeros(len(p), dtype=torch.long), lo, hi)[0])
    # interleave the points of the crops to check the order does not matter
    p, i = torch.cat(pts), torch.cat(idx)
    perm = torch.randperm(len(p), generator=torch.Generator().manual_seed(0))
    batched = encoder(p[perm], i[perm], torch.cat(los), torch.cat(his))
    for b in range(len(CROPS)):
        assert _maxerr(batched[b], singles[b]) <= 5e-5


def test_point_on_upper_face_keeps_reference_cell():
    """pn_x == 1 gives ix = 24 as in the reference; the last such cell (24^3) is pooled alone and
    dropped from the grid, and must not leak into the next crop of a batch."""
    encoder, _ = nt.random_backbone(0)
    lo = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    hi = lo + 1.2
    p = torch.tensor([[1.2, 1.2 - 1e-4, 1.2 - 1e-4], [1.0 + 1e-4, 1e-4, 1e-4]])
    cells = encoder.point_cells(p, torch.tensor([0, 1]), lo, hi)
    assert cells.tolist() == [24 ** 3, 0]
    with torch.no_grad():
        both = encoder(p, torch.tensor([0, 1]), lo, hi)
        alone = encoder(p[1:], torch.tensor([0]), lo[1:], hi[1:])
    assert _maxerr(both[1], alone[0]) <= 5e-5


def test_nets_are_differentiable():
    encoder, decoder = nt.random_backbone(1)
    encoder.train(), decoder.train()
    g = torch.Generator().manual_seed(0)
    lo = torch.zeros(2, 3)
    hi = lo + 1.2
    p = torch.rand(500, 3, generator=g) * 1.2
    ci = torch.randint(0, 2, (500,), generator=g)
    q = torch.rand(2, 64, 3, generator=g) * 1.2
    logits = decoder(encoder(p, ci, lo, hi), lo, hi, q)
    logits.sum().backward()
    for module in (encoder, decoder):
        for name, prm in module.named_parameters():
            assert prm.grad is not None and torch.isfinite(prm.grad).all(), name
    assert encoder.fc_pos.weight.grad.abs().sum() > 0


def test_checkpoint_round_trip_and_strict_keys(tmp_path, golden_dir):
    encoder, decoder = nt.random_backbone(3)
    fusion = nt.random_fusion(3)
    nt.save_backbone(tmp_path / "b.pt", encoder, decoder, optimizer={"state": {}})
    nt.save_fusion(tmp_path / "f.pt", fusion)
    ckpt = torch.load(tmp_path / "b.pt", weights_only=False)
    official = torch.load(golden_dir / "backbone_random.pt", weights_only=False)["model"]
    assert {k: tuple(v.shape) for k, v in ckpt["model"].items()} == \
        {k: tuple(v.shape) for k, v in official.items()}
    assert {"epoch_it", "it", "loss_val_best", "optimizer"} <= ckpt.keys()
    enc2, dec2 = nt.load_backbone(tmp_path / "b.pt")
    for a, b in zip(list(encoder.state_dict().values()) + list(decoder.state_dict().values()),
                    list(enc2.state_dict().values()) + list(dec2.state_dict().values())):
        assert torch.equal(a, b)
    assert torch.equal(nt.load_fusion(tmp_path / "f.pt").conv3d1.weight, fusion.conv3d1.weight)

    sd = dict(ckpt["model"])
    sd.pop("decoder.fc_out.bias")
    sd["encoder.extra.weight"] = torch.zeros(1)
    torch.save({"model": sd}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=r"missing \['decoder.fc_out.bias'\].*unexpected \['encoder.extra.weight'\]"):
        nt.load_backbone(tmp_path / "bad.pt")
    torch.save({"state": sd}, tmp_path / "nomodel.pt")
    with pytest.raises(ValueError, match="no 'model' entry"):
        nt.load_backbone(tmp_path / "nomodel.pt")
    with pytest.raises(ValueError, match="FusionNet"):
        nt.load_fusion(tmp_path / "b.pt")
