"""tools/train: crops, shards from the real simulator, both training stages end to end (tiny sizes)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tools.export import nets_torch as nets  # noqa: E402
from tools.train import common, crops as C  # noqa: E402
from tools.train import train_backbone as tb  # noqa: E402
from tools.train import train_fusion as tf  # noqa: E402
from tools.train.data import CropSet, _dihedral  # noqa: E402
from tools.train.make_data import get_data_config, make_shard  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "tools" / "train" / "configs"
TINY_CROPS = {"max_points": 256, "n_uniform": 64, "n_surface": 64, "min_points": 16}


def _tiny(stage: str, root: Path) -> dict:
    cfg = common.load_config(CONFIGS / f"{stage}.yaml")
    cfg["data"]["root"] = str(root / "data")
    cfg["data"]["crops"].update(TINY_CROPS)
    for split in cfg["data"]["splits"].values():
        split.update(windows_per_shard=1, max_crops_per_window=3, flight_s=3.0, window_scans=3, max_scans=2)
    cfg["out_dir"] = str(root / stage)
    cfg["threads"] = 2
    cfg["train"].update(batch_size=2, val_every=2, ckpt_every=2, log_every=1, refresh_every=2,
                        val_max_crops=2, val_batch_size=2, warmup_steps=0, reserve_s=0)
    return cfg


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Tiny backbone + fusion shards rendered from the simulator."""
    root = tmp_path_factory.mktemp("train")
    cfgs = {s: _tiny(s, root) for s in ("backbone", "fusion")}
    for stage, splits in (("backbone", ("train", "val")), ("fusion", ("fusion_train", "fusion_val"))):
        data = get_data_config(cfgs[stage])
        for split in splits:
            for i in range(2 if split == "train" else 1):
                make_shard(data, split, i)
    return root, cfgs


def test_shipped_configs_parse():
    for stage in ("backbone", "backbone_dilated", "fusion", "fusion_dilated"):
        cfg = common.load_config(CONFIGS / f"{stage}.yaml")
        data = get_data_config(cfg)
        assert data.crops.n_queries == 2048 and data.splits
        assert {cfg["train"]["train_split"], cfg["train"]["val_split"]} <= set(data.splits)


def test_amp_auto_is_bf16_only_where_it_runs_natively(monkeypatch):
    """`amp: auto` (the shipped configs) autocasts to bf16 only where oneDNN / CUDA run it natively: on an
    AVX2 CPU emulated bf16 made a backbone step 40x slower than fp32."""
    cpu = torch.device("cpu")
    for native in (True, False):
        monkeypatch.setattr(common, "fast_bf16", lambda dev, native=native: native)
        assert common.amp_dtype_for("auto", cpu) == (torch.bfloat16 if native else None)
        assert common.amp_dtype_for("bf16", cpu) == torch.bfloat16     # asked for explicitly: kept
        assert common.amp_dtype_for("none", cpu) is None
    monkeypatch.undo()
    assert common.fast_bf16(cpu) == bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    assert common.get_runtime(amp="auto").amp_dtype == common.amp_dtype_for("auto", cpu)
    with pytest.raises(ValueError, match="amp must be auto, bf16, fp16, none; got 'bfloat16'"):
        common.amp_dtype_for("bfloat16", cpu)
    for stage in ("backbone", "backbone_dilated", "fusion", "fusion_dilated"):
        assert common.load_config(CONFIGS / f"{stage}.yaml")["amp"] == "auto"


def test_voxel_members_match_brute_force():
    cfg = C.CropConfig()
    p = np.random.default_rng(0).uniform(-2.5, 2.5, (3000, 3))
    voxels, members = C.voxel_members(p, cfg)
    lo, hi = C.crop_bounds(voxels, cfg)
    for v in range(len(voxels)):
        inside = np.nonzero(np.all((p >= lo[v]) & (p < hi[v]), axis=1))[0]
        assert np.array_equal(np.sort(members[v]), inside)
    assert 1 < sum(map(len, members)) / len(p) <= 8


def test_queries_in_query_volume_and_near_surface():
    cfg = C.CropConfig()
    rng = np.random.default_rng(1)
    surf = np.column_stack([rng.uniform(2, 3, 500), np.full(500, -0.5), rng.uniform(0, 1, 500)])
    q = C.sample_queries(surf, (2, -1, 0), cfg, rng)
    assert q.shape == (cfg.n_queries, 3) and q.dtype == np.float32
    assert np.all(q >= [2, -1, 0]) and np.all(q < [3, 0, 1])
    assert np.median(np.abs(q[cfg.n_uniform:, 1] + 0.5)) < 0.04 < np.median(np.abs(q[:cfg.n_uniform, 1] + 0.5))


def test_dihedral_maps_crop_and_lattice_onto_itself():
    voxel = np.array([3, -2, 5])
    rng = np.random.default_rng(2)
    lattice = (np.round(rng.uniform(0, 1, (100, 3)) / 0.02) * 0.02 + voxel).astype(np.float32)
    for k in range(8):
        p, q = _dihedral(lattice, lattice, voxel, 1.0, k)
        assert np.all(p >= voxel - 1e-5) and np.all(p <= voxel + 1 + 1e-5)
        r = np.remainder(p.astype(np.float64) + 0.01, 0.02) - 0.01   # distance to the 2 cm lattice
        assert np.abs(r).max() < 1e-5
        # a rigid map: pairwise distances are kept
        assert np.allclose(np.linalg.norm(p[1:] - p[0], axis=1), np.linalg.norm(lattice[1:] - lattice[0], axis=1), atol=1e-5)


def test_shards_from_the_simulator(tiny):
    root, cfgs = tiny
    data = get_data_config(cfgs["backbone"])
    ds = CropSet(data.split_dir("train"), data.crops)
    assert len(ds) >= 2
    for i in range(len(ds)):
        cr = ds.crop(i)
        lo, hi = C.crop_bounds(cr["voxel"][None], data.crops)
        assert np.all(cr["points"] >= lo) and np.all(cr["points"] < hi)
        assert 16 < len(cr["points"]) <= 256
        assert np.all(cr["queries"] >= lo + 0.1 - 1e-6) and np.all(cr["queries"] < hi - 0.1 + 1e-6)
    occ = np.concatenate([ds.crop(i)["occ"] for i in range(len(ds))])
    assert 0.0 < occ.mean() < 1.0   # scenes have solid and free space near observed surfaces
    b = ds.batch(range(len(ds)), np.random.default_rng(0))
    assert b["points"].shape[0] == b["crop_index"].shape[0] and b["queries"].shape[1] == 128
    fus = CropSet(get_data_config(cfgs["fusion"]).split_dir("fusion_train"), data.crops)
    assert len(fus) and all(0 <= ds_scan.max() < 8 for ds_scan in (fus.crop(i)["scan"] for i in range(len(fus))))


def test_backbone_loss_decreases_on_a_fixed_batch(tiny):
    root, cfgs = tiny
    data = get_data_config(cfgs["backbone"])
    batch = CropSet(data.split_dir("train"), data.crops).batch([0])
    rt = common.Runtime(torch.device("cpu"), amp_dtype=None)
    model = tb.get_backbone(0)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = [tb.train_step(model, opt, batch, rt, grad_clip=1.0) for _ in range(8)]
    assert losses[-1] < 0.8 * losses[0], losses


def test_backbone_train_resume_and_official_loader(tiny):
    root, cfgs = tiny
    cfg = cfgs["backbone"]
    s1 = tb.train(copy.deepcopy(cfg), max_steps=2, progress=False)
    out = Path(cfg["out_dir"])
    assert s1["step"] == 2 and (out / "last.pt").is_file() and (out / "best.pt").is_file()
    s2 = tb.train(copy.deepcopy(cfg), resume=True, max_steps=3, progress=False)
    assert s2["step"] == 3 and s2["sessions"] == 2 and s2["crops_seen"] == 6
    rows = common.CsvLog(out / "train.csv", []).read()
    assert [int(r["step"]) for r in rows] == [1, 2, 3]
    assert (out / "val.csv").is_file() and (out / "curves.png").stat().st_size > 1000
    ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    assert ckpt["it"] == 3 and "optimizer" in ckpt and ckpt["train_state"]["step"] == 3
    best = torch.load(out / "best.pt", map_location="cpu", weights_only=False)["train_state"]
    assert best["last_val_step"] == best["best_step"] and best["last_val"]["iou_best"] == best["best_iou"]
    golden = Path(__file__).resolve().parents[2] / "shared" / "golden" / "backbone_random.pt"
    if golden.is_file():   # same key set as the official layout
        assert set(ckpt["model"]) == set(torch.load(golden, map_location="cpu", weights_only=False)["model"])
    enc, dec = nets.load_backbone(out / "last.pt")
    assert sum(p.numel() for p in enc.parameters()) + sum(p.numel() for p in dec.parameters()) == 935_585
    with pytest.raises(FileNotFoundError):
        tb.train(copy.deepcopy(cfg), resume=True, resume_from=str(root / "nope.pt"), max_steps=4, progress=False)


def test_fusion_identity_init_and_training(tiny):
    root, cfgs = tiny
    f = tf.identity_fusion()
    z = torch.rand(2, 128, 6, 6, 6)
    assert torch.allclose(f(z), z, atol=1e-6)
    cfg = cfgs["fusion"]
    cfg["backbone_checkpoints"] = [str(Path(cfgs["backbone"]["out_dir"]) / "last.pt"), str(root / "bb.pt")]
    if not Path(cfg["backbone_checkpoints"][0]).is_file():
        tb.train(copy.deepcopy(cfgs["backbone"]), max_steps=1, progress=False)
    state = tf.train(copy.deepcopy(cfg), max_steps=2, progress=False)
    out = Path(cfg["out_dir"])
    assert state["step"] == 2
    rows = common.CsvLog(out / "val.csv", []).read()
    assert int(rows[0]["step"]) == 0
    # step 0 is plain averaging: the identity fusion reproduces the mean's losses
    assert float(rows[0]["l_rec"]) == pytest.approx(float(rows[0]["l_rec_mean"]), rel=0.05, abs=1e-3)
    fusion = nets.load_fusion(out / "last.pt")
    assert isinstance(fusion, nets.FusionNet)
    s2 = tf.train(copy.deepcopy(cfg), resume=True, max_steps=3, progress=False)
    assert s2["step"] == 3


def test_fusion_input_is_the_runtime_weighted_mean(tiny):
    """sequence_latents with unobserved_weight < 1 gives the mean the runtime map keeps (NeuralMap.accumulate
    with latent_cell_weights, per scan), and at 1.0 the plain mean."""
    from nbx_edge.neural_map import NeuralMap, latent_cell_weights
    from tools.train.data import MAX_SCANS

    root, cfgs = tiny
    data = get_data_config(cfgs["fusion"])
    batch = CropSet(data.split_dir("fusion_train"), data.crops).batch(range(2), rng=None, device=torch.device("cpu"))
    torch.manual_seed(0)
    encoder = nets.Encoder().eval()
    with torch.no_grad():
        plain, _, count = tf.sequence_latents(encoder, batch)
        weighted, _, _ = tf.sequence_latents(encoder, batch, 0.3)
    pts, scan = batch["points"].numpy(), batch["scan_index"].numpy()
    crop = scan // MAX_SCANS
    m = NeuralMap(5, dense_capacity=2)
    dense = m.allocate_dense(m.allocate(np.arange(2, dtype=np.int64)))
    ones = NeuralMap(5, dense_capacity=2)
    ones.allocate_dense(ones.allocate(np.arange(2, dtype=np.int64)))
    for s_id in np.unique(scan):  # one scan of one crop at a time, as frames reach the runtime
        sel = scan == s_id
        b = int(crop[sel][0])
        lo, hi = batch["crop_lo"][b:b + 1].numpy(), batch["crop_hi"][b:b + 1].numpy()
        with torch.no_grad():
            z = encoder(batch["points"][sel], torch.zeros(int(sel.sum()), dtype=torch.long),
                        batch["crop_lo"][b:b + 1], batch["crop_hi"][b:b + 1]).float().numpy()
        w = latent_cell_weights(np.ascontiguousarray(pts[sel]), np.zeros(int(sel.sum()), np.int64), lo, hi, 1,
                                np.float32(0.3))
        m.accumulate(dense[b:b + 1], z, w)
        ones.accumulate(dense[b:b + 1], z)
    assert np.array_equal(m.count[:2], count.numpy().astype(np.int32)) and count.min() >= 1
    assert np.allclose(weighted.numpy(), m.latent_mean(dense), atol=1e-5)
    assert np.allclose(plain.numpy(), ones.latent_mean(dense), atol=1e-5)
    assert np.any(m.weight_sum[:2] != m.count[:2, None, None, None])  # some cells unseen by some scans
    assert not np.allclose(weighted.numpy(), plain.numpy(), atol=1e-4)


def test_error_breakdown_agrees_with_validation(tiny):
    from tools.train.error_breakdown import error_breakdown

    root, cfgs = tiny
    data = get_data_config(cfgs["backbone"])
    valset = CropSet(data.split_dir("val"), data.crops)
    model = tb.get_backbone(3)
    rt = common.Runtime(torch.device("cpu"), amp_dtype=None)
    n = min(4, len(valset))
    res = error_breakdown(model, valset, tau=0.5, n_crops=n, batch_size=3)
    ref = tb.validate(model, valset, rt, [0.5], batch_size=2, max_crops=n)
    assert res["iou"] == pytest.approx(ref["iou@0.5"], abs=1e-6)
    assert sum(r["queries"] for r in res["buckets"]) == n * valset.cfg.n_uniform
    for key in ("miss_share", "false_alarm_share"):
        total = sum(r[key] for r in res["buckets"])
        assert total == pytest.approx(1.0) or total == 0.0


def test_dilated_labels_grow_the_solids_and_are_not_mixed(tiny, tmp_path):
    root, cfgs = tiny
    cfg = copy.deepcopy(cfgs["backbone"])
    cfg["data"]["root"] = str(tmp_path / "data")
    cfg["data"]["crops"]["label_dilate_m"] = 0.03
    dil = get_data_config(cfg)
    make_shard(dil, "train", 0)
    solid = get_data_config(cfgs["backbone"])
    a = CropSet(solid.split_dir("train"), solid.crops)
    b = CropSet(dil.split_dir("train"), dil.crops)
    n = sum(1 for i in range(len(a)) if a.index[i][0] == 0)          # shard 0's crops
    assert n == len(b) > 0
    for i in range(n):                                                # same scene, crops and queries
        ca, cb = a.crop(i), b.crop(i)
        assert np.array_equal(ca["queries"], cb["queries"]) and np.array_equal(ca["points"], cb["points"])
        assert np.all(cb["occ"][ca["occ"]])                           # every solid query stays occupied
    grown = sum(int((b.crop(i)["occ"] & ~a.crop(i)["occ"]).sum()) for i in range(n))
    assert grown > 0                                                  # and the 3 cm band adds some
    with pytest.raises(ValueError, match="label_dilate_m=0.03"):
        CropSet(dil.split_dir("train"), solid.crops)


def test_finetune_on_dilated_labels_resets_the_best_validation(tiny, tmp_path):
    root, cfgs = tiny
    solid = copy.deepcopy(cfgs["backbone"])
    solid["out_dir"] = str(tmp_path / "solid")
    s1 = tb.train(copy.deepcopy(solid), max_steps=2, progress=False)
    assert s1["label_dilate_m"] == 0.0
    dil = copy.deepcopy(solid)
    dil["data"]["root"] = str(tmp_path / "data_dilated")
    dil["data"]["crops"]["label_dilate_m"] = 0.03
    dil["out_dir"] = str(tmp_path / "dilated")
    data = get_data_config(dil)
    for split in ("train", "val"):
        make_shard(data, split, 0)
    s2 = tb.train(copy.deepcopy(dil), resume=True, resume_from=str(tmp_path / "solid" / "last.pt"), max_steps=4,
                  progress=False)
    assert s2["step"] == 4 and s2["label_dilate_m"] == 0.03
    assert s2["finetuned_from"] == {"checkpoint": str(tmp_path / "solid" / "last.pt"), "step": 2, "label_dilate_m": 0.0}
    best = torch.load(tmp_path / "dilated" / "best.pt", map_location="cpu", weights_only=False)["train_state"]
    assert best["best_step"] > 2   # chosen among the fine-tune's own validations only
