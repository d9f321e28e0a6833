"""Point-cloud files: binary PCD (v0.7) and binary PLY with arbitrary per-point fields.

The kit writes its own files rather than going through open3d so that extra fields (the ground-truth
class, the true position) survive; the files stay readable by PCL, CloudCompare and
``open3d.io.read_point_cloud`` (which keeps ``x y z``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import DataFormatError, MissingFileError
from .utils import atomic_path

_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4",
              ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4"}
_PLY_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8", "uchar": "u1",
              "uint8": "u1", "char": "i1", "int8": "i1", "ushort": "<u2", "uint16": "<u2",
              "short": "<i2", "int16": "<i2", "uint": "<u4", "uint32": "<u4", "int": "<i4",
              "int32": "<i4"}
_PLY_NAMES = {"<f4": "float", "<f8": "double", "|u1": "uchar", "|i1": "char", "<u2": "ushort",
              "<i2": "short", "<u4": "uint", "<i4": "int"}


def _structured(fields: dict[str, np.ndarray]) -> np.ndarray:
    n = {len(v) for v in fields.values()}
    if len(n) != 1:
        raise ValueError(f"all fields need the same length, got {n}")
    dtype = [(k, np.asarray(v).dtype.newbyteorder("<") if np.asarray(v).dtype.itemsize > 1
              else np.asarray(v).dtype) for k, v in fields.items()]
    arr = np.empty(n.pop(), dtype=dtype)
    for k, v in fields.items():
        arr[k] = v
    return arr


def write_pcd(path: str | os.PathLike, fields: dict[str, np.ndarray]) -> None:
    """Write a binary PCD with the given per-point fields (must include x, y, z)."""
    arr = _structured(fields)
    types, sizes = [], []
    for name in arr.dtype.names:
        dt = arr.dtype[name]
        kind = {"f": "F", "u": "U", "i": "I"}[dt.kind]
        types.append(kind)
        sizes.append(str(dt.itemsize))
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
              f"FIELDS {' '.join(arr.dtype.names)}\nSIZE {' '.join(sizes)}\nTYPE {' '.join(types)}\n"
              f"COUNT {' '.join('1' for _ in types)}\nWIDTH {len(arr)}\nHEIGHT 1\n"
              f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(arr)}\nDATA binary\n")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(arr.tobytes())


def read_pcd(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a PCD file (ascii or binary; not binary_compressed) -> {field: array}."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError("point cloud not found", path)
    raw = path.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DataFormatError("PCD header is incomplete (no DATA line)", path)
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        n = int(header["POINTS"][0])
        data_kind = header["DATA"][0].lower()
    except (KeyError, ValueError, IndexError) as e:
        raise DataFormatError(f"bad PCD header ({e})", path) from e
    if any(c != 1 for c in counts):
        raise DataFormatError("fields with COUNT > 1 are not supported", path)
    try:
        dtype = np.dtype([(nm, _PCD_TYPES[(t, s)]) for nm, t, s in zip(names, types, sizes)])
    except KeyError as e:
        raise DataFormatError(f"unsupported PCD field type {e}", path) from e
    if data_kind == "binary":
        body = raw[pos:]
        if len(body) < n * dtype.itemsize:
            raise DataFormatError(f"truncated: header says {n} points ({n * dtype.itemsize} bytes), "
                                  f"file has {len(body)} bytes of data", path)
        arr = np.frombuffer(body, dtype=dtype, count=n)
    elif data_kind == "ascii":
        rows = raw[pos:].decode("ascii").split()
        if len(rows) < n * len(names):
            raise DataFormatError(f"truncated: header says {n} points", path)
        vals = np.array(rows[: n * len(names)], dtype=np.float64).reshape(n, len(names))
        arr = np.empty(n, dtype=dtype)
        for i, nm in enumerate(names):
            arr[nm] = vals[:, i]
    else:
        raise DataFormatError(f"unsupported PCD DATA kind {data_kind!r}", path)
    out = {nm: np.array(arr[nm]) for nm in names}
    for nm in ("x", "y", "z"):
        if nm not in out:
            raise DataFormatError(f"PCD has no {nm!r} field", path)
        if not np.isfinite(out[nm]).all():
            raise DataFormatError(f"field {nm!r} contains NaN or infinite values", path)
    return out


def write_ply(path: str | os.PathLike, fields: dict[str, np.ndarray]) -> None:
    """Write a binary little-endian PLY with one vertex property per field."""
    arr = _structured(fields)
    props = "".join(f"property {_PLY_NAMES[arr.dtype[nm].str]} {nm}\n" for nm in arr.dtype.names)
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(arr)}\n{props}"
              "end_header\n")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(arr.tobytes())


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a binary little-endian or ascii PLY holding one vertex element."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError("point cloud not found", path)
    raw = path.read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise DataFormatError("not a PLY file (no 'ply' magic or no end_header)", path)
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt, n, props, in_vertex = None, 0, [], False
    for ln in lines:
        parts = ln.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                n = int(parts[2])
        elif parts[0] == "property" and in_vertex:
            if parts[1] == "list":
                raise DataFormatError("list properties are not supported", path)
            if parts[1] not in _PLY_TYPES:
                raise DataFormatError(f"unsupported PLY type {parts[1]!r}", path)
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    dtype = np.dtype(props)
    body = raw[end + len(b"end_header\n"):]
    if fmt == "binary_little_endian":
        if len(body) < n * dtype.itemsize:
            raise DataFormatError(f"truncated: header says {n} vertices", path)
        arr = np.frombuffer(body, dtype=dtype, count=n)
        out = {nm: np.array(arr[nm]) for nm in dtype.names}
    elif fmt == "ascii":
        vals = np.array(body.decode("ascii").split()[: n * len(props)], dtype=np.float64)
        if vals.size < n * len(props):
            raise DataFormatError(f"truncated: header says {n} vertices", path)
        vals = vals.reshape(n, len(props))
        out = {nm: vals[:, i].astype(dt) for i, (nm, dt) in enumerate(props)}
    else:
        raise DataFormatError(f"unsupported PLY format {fmt!r}", path)
    for nm in ("x", "y", "z"):
        if nm not in out:
            raise DataFormatError(f"PLY has no {nm!r} property", path)
        if not np.isfinite(out[nm]).all():
            raise DataFormatError(f"property {nm!r} contains NaN or infinite values", path)
    return out


def write_cloud(path: str | os.PathLike, fields: dict[str, np.ndarray]) -> None:
    (write_ply if str(path).endswith(".ply") else write_pcd)(path, fields)


def read_cloud(path: str | os.PathLike) -> dict[str, np.ndarray]:
    return (read_ply if str(path).endswith(".ply") else read_pcd)(path)
