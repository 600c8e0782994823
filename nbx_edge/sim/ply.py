"""Binary little-endian PLY for triangle meshes (vertices float64 -> stored float32 or double)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_ply(path, vertices: np.ndarray, faces: np.ndarray, double: bool = True) -> None:
    """Write vertices [V,3] and triangle faces [F,3] (int) as a binary PLY."""
    v = np.asarray(vertices, dtype=np.float64 if double else np.float32)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"need vertices [V,3] and faces [F,3], got {v.shape} and {f.shape}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError("face indices out of range")
    t = "double" if double else "float"
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(v)}\nproperty {t} x\nproperty {t} y\nproperty {t} z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    rec = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"] = 3
    rec["i"] = f
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.astype("<f8" if double else "<f4").tobytes())
        fh.write(rec.tobytes())


def read_ply(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a binary little-endian triangle PLY as written by write_ply (x, y, z float or
    double first, then a uchar/int face list): (vertices [V,3] float64, faces [F,3] int64)."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    lines = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: only binary_little_endian PLY is supported")
    n_v = n_f = 0
    vprops: list[str] = []
    current = None
    for ln in lines:
        parts = ln.split()
        if parts[:1] == ["element"]:
            current = parts[1]
            if current == "vertex":
                n_v = int(parts[2])
            elif current == "face":
                n_f = int(parts[2])
        elif parts[:1] == ["property"] and current == "vertex":
            vprops.append(parts[1])
        elif parts[:2] == ["property", "list"] and current == "face" and parts[2:4] != ["uchar", "int"]:
            raise ValueError(f"{path}: face list must be 'uchar int'")
    sizes = {"float": 4, "double": 8}
    if len(vprops) != 3 or any(p not in sizes for p in vprops) or len(set(vprops)) != 1:
        raise ValueError(f"{path}: vertices must be exactly x, y, z as float or double")
    body = memoryview(data)[end + len(b"end_header\n") :]
    vbytes = n_v * 3 * sizes[vprops[0]]
    fbytes = n_f * 13
    if len(body) < vbytes + fbytes:
        raise ValueError(f"{path}: truncated ({len(body)} bytes of data, need {vbytes + fbytes})")
    v = np.frombuffer(body[:vbytes], dtype="<f8" if vprops[0] == "double" else "<f4").reshape(n_v, 3)
    rec = np.frombuffer(body[vbytes : vbytes + fbytes], dtype=[("n", "u1"), ("i", "<i4", (3,))])
    if n_f and np.any(rec["n"] != 3):
        raise ValueError(f"{path}: only triangle faces are supported")
    return v.astype(np.float64), rec["i"].astype(np.int64)
