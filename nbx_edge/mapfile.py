"""The map file (map.nbx): versioned, checksummed, pickle-free container of a map's arrays.

Layout (little endian):
    magic  b"NBXEMAP\\n"                  8 bytes
    version                               uint32 (FORMAT_VERSION)
    header length H                       uint64
    header                                H bytes UTF-8 JSON: {"meta": {...}, "arrays":
                                          [{"name", "dtype", "shape", "offset", "nbytes"}, ...]}
    array data                            raw C-order bytes at 64-byte aligned offsets
                                          (relative to the start of the data section)
    sha256                                32 bytes over everything before it
Writes go to a temporary file in the same folder, fsync'd, then os.replace'd over the target, so
a crash or error never leaves a half-written map and never touches an existing one. Any damage
(truncation, flipped bits, wrong magic, unknown version, bad header) raises MapFileError.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import tempfile
from pathlib import Path

import numpy as np

MAGIC = b"NBXEMAP\n"
FORMAT_VERSION = 1
ALLOWED_DTYPES = {"bool", "int8", "uint8", "int16", "int32", "int64", "float16", "float32", "float64"}
_ALIGN = 64


class MapFileError(ValueError):
    """The map file is corrupt, truncated, foreign or of an unsupported version."""


def save(path, meta: dict, arrays: dict[str, np.ndarray]) -> None:
    """Atomically write meta (JSON-able) and named numpy arrays to path."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"map path {path} is a directory")
    entries, offset = [], 0
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        if a.dtype.name not in ALLOWED_DTYPES:
            raise TypeError(f"array {name!r} has unsupported dtype {a.dtype}")
        offset = -(-offset // _ALIGN) * _ALIGN
        entries.append({"name": name, "dtype": a.dtype.name, "shape": list(a.shape), "offset": offset,
                        "nbytes": int(a.nbytes)})
        offset += a.nbytes
    header = json.dumps({"meta": meta, "arrays": entries}).encode()
    h = hashlib.sha256()
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "wb") as f:
            def put(b):
                h.update(b)
                f.write(b)

            put(MAGIC + struct.pack("<IQ", FORMAT_VERSION, len(header)) + header)
            pos = 0
            for e, a in zip(entries, arrays.values()):
                if e["offset"] > pos:
                    put(b"\0" * (e["offset"] - pos))
                put(np.ascontiguousarray(a).tobytes())
                pos = e["offset"] + e["nbytes"]
            f.write(h.digest())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
        os.fsync(dfd)
        os.close(dfd)
    except OSError:
        pass


def load(path) -> tuple[dict, dict[str, np.ndarray]]:
    """Read and verify a map file; returns (meta, arrays). Raises MapFileError on any damage."""
    path = Path(path)
    try:
        buf = path.read_bytes()
    except FileNotFoundError:
        raise
    except OSError as e:
        raise MapFileError(f"cannot read map file {path}: {e}") from None
    head = len(MAGIC) + 12
    if len(buf) < head + 32 or buf[: len(MAGIC)] != MAGIC:
        raise MapFileError(f"{path} is not an nbx-edge map file (bad magic or too short)")
    version, hlen = struct.unpack("<IQ", buf[len(MAGIC):head])
    if version != FORMAT_VERSION:
        raise MapFileError(f"{path}: map format version {version} is not supported (this is version "
                           f"{FORMAT_VERSION})")
    body, digest = buf[:-32], buf[-32:]
    if hashlib.sha256(body).digest() != digest:
        raise MapFileError(f"{path}: checksum mismatch, the file is corrupt or truncated")
    if head + hlen > len(body):
        raise MapFileError(f"{path}: header length out of range")
    try:
        header = json.loads(body[head: head + hlen].decode())
        meta, entries = header["meta"], header["arrays"]
    except (ValueError, KeyError, TypeError) as e:
        raise MapFileError(f"{path}: unreadable header ({e})") from None
    if not isinstance(meta, dict) or not isinstance(entries, list) or not all(
            isinstance(e, dict) and isinstance(e.get("name"), str) for e in entries):
        raise MapFileError(f"{path}: unreadable header (meta must be an object, arrays a list of named entries)")
    data = memoryview(body)[head + hlen:]
    arrays = {}
    for e in entries:
        try:
            dtype = np.dtype(e["dtype"]) if e["dtype"] in ALLOWED_DTYPES else None
            shape = tuple(int(s) for s in e["shape"])
            off, nbytes = int(e["offset"]), int(e["nbytes"])
        except (KeyError, TypeError, ValueError) as ex:
            raise MapFileError(f"{path}: bad array entry {e!r} ({ex})") from None
        if dtype is None:
            raise MapFileError(f"{path}: array {e.get('name')!r} has unsupported dtype {e['dtype']!r}")
        if any(s < 0 for s in shape) or math.prod(shape) * dtype.itemsize != nbytes \
                or off < 0 or off + nbytes > len(data):
            raise MapFileError(f"{path}: array {e['name']!r} is out of bounds or inconsistent")
        arrays[e["name"]] = np.frombuffer(data[off: off + nbytes], dtype=dtype).reshape(shape).copy()
    return meta, arrays
