"""File faults: missing or corrupt models (the error names the file and the expected hash), a
truncated or corrupted map file (refused; the file is left as it was), a read-only or full disk
while saving (the previous map stays intact), config errors that say what to change."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nbx_edge import Edge, EdgeConfig
from nbx_edge.config import ConfigError
from nbx_edge.mapfile import MapFileError
from nbx_edge.nets import ModelError, Nets, default_model_dir

from fault_helpers import SMALL, make_edge, small_depth
from test_faults_depth import T_CAM


@pytest.fixture(scope="module")
def models_copy(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("models")
    for f in default_model_dir().iterdir():
        if f.is_file():
            shutil.copy2(f, out / f.name)
    return out


def _fresh(models_copy, tmp_path) -> Path:
    d = tmp_path / "m"
    shutil.copytree(models_copy, d)
    return d


def test_missing_and_corrupt_models_are_named(models_copy, tmp_path):
    d = _fresh(models_copy, tmp_path)
    manifest = json.loads((d / "manifest.json").read_text())
    enc = manifest["graphs"]["int8"]["encoder"]
    # one flipped byte in the middle of the encoder
    raw = bytearray((d / enc).read_bytes())
    raw[len(raw) // 2] ^= 0x01
    (d / enc).write_bytes(bytes(raw))
    with pytest.raises(ModelError) as e:
        Nets.load(d)
    msg = str(e.value)
    assert str(d / enc) in msg and manifest["files"][enc]["sha256"] in msg and "sha256 mismatch" in msg
    with pytest.raises(ModelError, match="sha256 mismatch"):
        Edge(EdgeConfig(model_dir=str(d)))
    # a truncated file, a missing file
    (d / enc).write_bytes(bytes(raw[:1000]))
    with pytest.raises(ModelError, match=manifest["files"][enc]["sha256"]):
        Nets.load(d)
    (d / enc).unlink()
    with pytest.raises(ModelError, match=f"{enc} missing"):
        Nets.load(d)


@pytest.mark.parametrize("damage,match", [
    (lambda m: "{not json", "invalid JSON"),
    (lambda m: json.dumps({**m, "format_version": 99}), "format_version 99"),
    (lambda m: json.dumps({k: v for k, v in m.items() if k != "graphs"}), "graphs"),
    (lambda m: json.dumps({k: v for k, v in m.items() if k != "files"}), "files"),
    (lambda m: json.dumps({**m, "graphs": {"fp32": m["graphs"]["fp32"]}}), "int8"),
    (lambda m: json.dumps([1, 2, 3]), "manifest"),
])
def test_damaged_manifest_is_a_model_error(models_copy, tmp_path, damage, match):
    d = _fresh(models_copy, tmp_path)
    m = json.loads((d / "manifest.json").read_text())
    (d / "manifest.json").write_text(damage(m))
    with pytest.raises(ModelError, match=match):
        Nets.load(d, precision="int8")
    shutil.rmtree(d)
    with pytest.raises(ModelError, match="not found"):
        Nets.load(d)


@pytest.fixture(scope="module")
def saved_map(tmp_path_factory):
    e = make_edge(decode_max_voxels_per_frame=2)
    for i in range(2):
        e.integrate(small_depth(i, 1000, patch=True), T_CAM, SMALL)
    e.flush()
    p = tmp_path_factory.mktemp("map") / "good.nbxmap"
    e.save(p)
    return e, p


def test_truncated_or_corrupted_map_is_refused_and_left_as_is(saved_map, tmp_path):
    edge, good = saved_map
    data = good.read_bytes()
    rng = np.random.default_rng(0)
    cases = [data[:n] for n in (0, 7, 20, 100, len(data) // 2, len(data) - 1)]
    for _ in range(8):
        b = bytearray(data)
        b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
        cases.append(bytes(b))
    cases.append(b"PK\x03\x04" + data[4:])  # someone else's file
    for i, c in enumerate(cases):
        p = tmp_path / f"bad{i}.nbxmap"
        p.write_bytes(c)
        with pytest.raises(MapFileError):
            Edge.load(p, models=edge.nets)
        assert p.read_bytes() == c  # refused, untouched
    # and the good one still loads, identically
    e2 = Edge.load(good, models=edge.nets)
    pts = np.random.default_rng(1).uniform(-1, 4, (2000, 3))
    assert np.array_equal(e2.occupancy(pts)[1], edge.occupancy(pts)[1])


def _checksummed(header: dict, data: bytes = b"") -> bytes:
    import struct

    from nbx_edge import mapfile

    h = json.dumps(header).encode()
    body = mapfile.MAGIC + struct.pack("<IQ", mapfile.FORMAT_VERSION, len(h)) + h + data
    return body + hashlib.sha256(body).digest()


@pytest.mark.parametrize("header", [
    {"meta": {}, "arrays": 5},
    {"meta": {}, "arrays": [{"dtype": "uint8", "shape": [1], "offset": 0, "nbytes": 1}]},
    {"meta": {}, "arrays": [{"name": [1], "dtype": "uint8", "shape": [1], "offset": 0, "nbytes": 1}]},
    {"meta": {}, "arrays": [{"name": "a", "dtype": "uint8", "shape": [2 ** 32, 2 ** 32], "offset": 0, "nbytes": 0}]},
    {"meta": {}, "arrays": [7]},
    {"meta": [], "arrays": []},
    {"meta": {"frames": 1}, "arrays": []},  # no config
    {"meta": {"config": {"voxel_size_cm": 100}}, "arrays": []},
])
def test_well_checksummed_but_foreign_map_is_refused(saved_map, tmp_path, header):
    """A file with a valid checksum but a header nbx-edge never writes (a crafted or foreign file)."""
    edge, _ = saved_map
    p = tmp_path / "crafted.nbxmap"
    p.write_bytes(_checksummed(header, b"\0" * 8))
    with pytest.raises((MapFileError, ConfigError)):
        Edge.load(p, models=edge.nets)


def _ro_mount(tmp_path, size="4m"):
    """A tmpfs we can remount read-only (needs root); None where mounting is not allowed."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return None
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)], capture_output=True)
    return mnt if r.returncode == 0 else None


def test_save_onto_a_read_only_directory_keeps_the_previous_map(saved_map, tmp_path):
    edge, good = saved_map
    mnt = _ro_mount(tmp_path)
    if mnt is None and os.geteuid() == 0:
        pytest.skip("root without mount(8): a read-only directory cannot be made here")
    target_dir = mnt if mnt is not None else tmp_path / "ro"
    target_dir.mkdir(exist_ok=True)
    try:
        target = target_dir / "map.nbxmap"
        shutil.copy2(good, target)
        before = target.read_bytes()
        if mnt is not None:
            subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        else:
            target_dir.chmod(0o500)
        with pytest.raises(OSError):
            edge.save(target)
        assert target.read_bytes() == before
        assert sorted(p.name for p in target_dir.iterdir()) == ["map.nbxmap"]  # no temp file left
        Edge.load(target, models=edge.nets)
    finally:
        if mnt is not None:
            subprocess.run(["umount", str(mnt)], check=False)
        else:
            target_dir.chmod(0o700)


def test_disk_full_while_saving_keeps_the_previous_map(saved_map, tmp_path):
    """A real write error in the middle of a save: ENOSPC on a small tmpfs (root), else EFBIG from
    RLIMIT_FSIZE in a child process."""
    edge, good = saved_map
    size = good.stat().st_size
    mnt = _ro_mount(tmp_path, size=f"{(size * 3 // 2) // 4096 * 4096 + 4096}")
    if mnt is not None:
        try:
            target = mnt / "map.nbxmap"
            shutil.copy2(good, target)
            before = target.read_bytes()
            with pytest.raises(OSError):
                edge.save(target)  # the temp copy does not fit next to the old map
            assert target.read_bytes() == before
            assert sorted(p.name for p in mnt.iterdir()) == ["map.nbxmap"]
        finally:
            subprocess.run(["umount", str(mnt)], check=False)
    target = tmp_path / "map.nbxmap"
    shutil.copy2(good, target)
    before = target.read_bytes()
    code = f"""
import resource, signal, sys
import numpy as np
from nbx_edge import mapfile
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
meta, arrays = mapfile.load({str(good)!r})
resource.setrlimit(resource.RLIMIT_FSIZE, ({size // 2}, {size // 2}))
try:
    mapfile.save({str(target)!r}, meta, arrays)
except OSError as e:
    print("refused", e.errno)
    sys.exit(0)
sys.exit(1)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "refused" in r.stdout, r.stdout + r.stderr
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".map")) == []


@pytest.mark.parametrize("text,words", [
    ("voxel_size: 1.0", ["voxel_size", "voxel_size_m"]),                      # unit missing from the name
    ("voxel_size_cm: 100", ["voxel_size_cm", "voxel_size_m"]),                # wrong unit
    ("voxel_size_m: 1m", ["voxel_size_m", "number"]),                         # a unit in the value
    ("voxel_size_m: -1", ["voxel_size_m", "[0.05, 10.0]"]),
    ("depth_max_m: 3000", ["depth_max_m", "100"]),                            # millimetres for metres
    ("sampling_ratio: 5", ["sampling_ratio", "(0.0, 1.0]"]),                  # percent for a fraction
    ("map_frame: NEDD", ["map_frame", "ned"]),
    ("model_precision: int4", ["model_precision", "int8"]),
    ("inference_threads: 0", ["inference_threads", "[1, 64]"]),
    ("- a\n- b", ["mapping"]),
    ("voxel_size_m: [1", ["YAML"]),
])
def test_config_errors_say_what_to_change(text, words):
    with pytest.raises(ConfigError) as e:
        EdgeConfig.from_yaml(text + "\n")
    for w in words:
        assert w in str(e.value), (w, str(e.value))


@pytest.mark.parametrize("text,words", [
    ("edge: {voxel_size_m: 1.0}\ncamera: {mount: sideways}", ["camera.mount", "forward"]),
    ("edge: {}\ncamrea: {}", ["camrea", "camera"]),
    ("mavlink: {pose_rate: 50}", ["pose_rate", "pose_rate_hz"]),
    ("mavlink: {pose_rate_hz: fast}", ["pose_rate_hz", "number"]),
    ("mavlink: {pose_rate_hz: 0}", ["mavlink.pose_rate_hz", "> 0"]),
    ("run: {pose_wait_s: -1}", ["run.pose_wait_s", ">= 0"]),
    ("camera: {intrinsics: {width: 640}}", ["camera.intrinsics"]),
])
def test_run_config_errors_say_what_to_change(tmp_path, text, words):
    from nbx_edge.run import RunConfig

    p = tmp_path / "cfg.yaml"
    p.write_text(text + "\n")
    with pytest.raises(ConfigError) as e:
        cfg = RunConfig.from_yaml(p)
        cfg.camera.get_intrinsics()
        cfg.camera.get_T_body_cam()
    for w in words:
        assert w in str(e.value), (w, str(e.value))
