"""Column names, units and atomic writers for every file the pipeline produces.

Units live in Parquet field metadata (key ``unit``) so that a table read with pandas, polars,
duckdb or pyarrow still says what its numbers mean. Every writer goes through a temporary file in
the destination folder and an atomic rename: an interrupted run never leaves a half-written output.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

UNIT_KEY = b"unit"
FRAME_KEY = b"frame"

#: Units of the normalised IMU table (``imu.parquet``).
IMU_UNITS: dict[str, str] = {
    "t_ns": "ns",
    "gyro_x": "rad/s",
    "gyro_y": "rad/s",
    "gyro_z": "rad/s",
    "accel_x": "m/s^2",
    "accel_y": "m/s^2",
    "accel_z": "m/s^2",
}

#: Units of a ground-truth pose table (``truth.parquet``).
TRUTH_UNITS: dict[str, str] = {
    "t_ns": "ns",
    "qw": "1",
    "qx": "1",
    "qy": "1",
    "qz": "1",
    "px": "m",
    "py": "m",
    "pz": "m",
}


_NUMPY_TYPES = {pa.int8(): np.int8, pa.int16(): np.int16, pa.int32(): np.int32, pa.int64(): np.int64,
                pa.uint8(): np.uint8, pa.uint16(): np.uint16, pa.uint32(): np.uint32, pa.uint64(): np.uint64,
                pa.float32(): np.float32, pa.float64(): np.float64}


def column_values(table: pa.Table, name: str) -> np.ndarray:
    """A numeric or boolean column of ``table`` as a numpy array (a copy when it spans several chunks).

    Why not ``ChunkedArray.to_numpy``: pyarrow imports pandas on its first call (0.25-0.3 s, paid by
    every ``flightfuse flow`` process, which has no other use for pandas). A primitive column without
    nulls is its data buffer; a boolean one is bit-packed, so it goes through a cast to uint8; anything
    else through pyarrow's own conversion."""
    parts = []
    for chunk in table.column(name).chunks:
        dtype = _NUMPY_TYPES.get(chunk.type)
        if dtype is not None and chunk.null_count == 0:
            parts.append(np.frombuffer(chunk.buffers()[1], dtype, len(chunk), chunk.offset * np.dtype(dtype).itemsize))
        elif pa.types.is_boolean(chunk.type) and chunk.null_count == 0:
            import pyarrow.compute as pc

            as_bytes = pc.cast(chunk, pa.uint8())
            parts.append(np.frombuffer(as_bytes.buffers()[1], np.uint8, len(as_bytes), as_bytes.offset).astype(bool))
        else:
            parts.append(chunk.to_numpy(zero_copy_only=False))
    if not parts:
        return table.column(name).to_numpy()
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


_ARROW_TYPES = {np.dtype(v): k for k, v in _NUMPY_TYPES.items()}


def arrow_array(values) -> pa.Array:
    """A numeric or boolean numpy array, or a sequence of str, as an Arrow array, from buffers.

    Why not ``pa.array``: its first call imports pandas (0.2-0.3 s of every ``flightfuse flow``
    process, as ``to_numpy`` does: see column_values). A numeric array's data is its buffer; booleans
    are bit-packed (little-endian bit order, Arrow's); strings are their UTF-8 bytes and offsets. An
    Arrow array passes through, anything else (objects, None among the strings) goes to ``pa.array``."""
    if isinstance(values, pa.Array):
        return values
    if isinstance(values, np.ndarray) and values.ndim == 1:
        if values.dtype == np.bool_:
            bits = np.packbits(values, bitorder="little")
            return pa.Array.from_buffers(pa.bool_(), values.size, [None, pa.py_buffer(bits)])
        arrow_type = _ARROW_TYPES.get(values.dtype) if values.dtype.isnative else None
        if arrow_type is not None:
            return pa.Array.from_buffers(arrow_type, values.size, [None, pa.py_buffer(np.ascontiguousarray(values))])
    items = values.tolist() if isinstance(values, np.ndarray) else list(values)
    if all(isinstance(v, str) for v in items):
        encoded = [v.encode("utf-8") for v in items]
        offsets = np.zeros(len(encoded) + 1, np.int32)
        np.cumsum([len(b) for b in encoded], out=offsets[1:])
        return pa.Array.from_buffers(pa.string(), len(encoded), [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(encoded))])
    return pa.array(values)


def arrow_table(columns: Mapping[str, Any]) -> pa.Table:
    """``pa.table(columns)`` with every column through :func:`arrow_array` (no pandas import)."""
    return pa.Table.from_arrays([arrow_array(v) for v in columns.values()], names=list(columns))


def with_units(schema: pa.Schema, units: Mapping[str, str], frames: Mapping[str, str] | None = None) -> pa.Schema:
    """Return ``schema`` with a ``unit`` (and optional ``frame``) entry in each named field's metadata."""
    fields = []
    for field in schema:
        meta = dict(field.metadata or {})
        if field.name in units:
            meta[UNIT_KEY] = units[field.name].encode()
        if frames and field.name in frames:
            meta[FRAME_KEY] = frames[field.name].encode()
        fields.append(field.with_metadata(meta) if meta else field)
    return pa.schema(fields, metadata=schema.metadata)


def field_units(schema: pa.Schema) -> dict[str, str]:
    """The ``unit`` metadata of every field that has one."""
    return {f.name: f.metadata[UNIT_KEY].decode() for f in schema if f.metadata and UNIT_KEY in f.metadata}


@contextlib.contextmanager
def atomic_path(dest: str | os.PathLike[str], suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``dest``; rename it onto ``dest`` only if the block succeeds.

    The temporary lives in the destination folder so the final ``os.replace`` is atomic on POSIX.
    Works for files and for directories (a ROS 2 bag is a directory).
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=suffix + ".part", dir=dest.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    tmp.unlink()  # callers create it (file or directory) themselves
    try:
        yield tmp
        if dest.is_dir() and not dest.is_symlink():
            _rmtree(dest)
        os.replace(tmp, dest)
    except BaseException:
        if tmp.is_dir():
            _rmtree(tmp)
        elif tmp.exists():
            tmp.unlink()
        raise


def _rmtree(path: Path) -> None:
    import shutil

    shutil.rmtree(path)


def write_table(table: pa.Table, dest: str | os.PathLike[str], units: Mapping[str, str] | None = None,
                metadata: Mapping[str, Any] | None = None) -> None:
    """Write ``table`` to Parquet atomically, with field units and JSON table metadata."""
    schema = table.schema
    if units:
        schema = with_units(schema, units)
    if metadata:
        meta = dict(schema.metadata or {})
        meta[b"flightfuse"] = json.dumps(metadata, sort_keys=True).encode()
        schema = schema.with_metadata(meta)
    table = table.cast(schema)
    with atomic_path(dest) as tmp:
        pq.write_table(table, tmp, compression="zstd", compression_level=1)


def write_json(obj: Any, dest: str | os.PathLike[str]) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    with atomic_path(dest) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def write_yaml(obj: Any, dest: str | os.PathLike[str], header: str = "", flow_lists: bool = True) -> None:
    """Write ``obj`` as block-style YAML (short lists inline when ``flow_lists``), atomically,
    with an optional comment header."""
    import yaml

    text = yaml.safe_dump(obj, sort_keys=False, default_flow_style=None if flow_lists else False)
    if flow_lists and text.lstrip().startswith("{"):  # a flat mapping would come out as one flow line
        text = yaml.safe_dump(obj, sort_keys=False, default_flow_style=False)
    if header:
        text = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines()) + text
    with atomic_path(dest) as tmp:
        tmp.write_text(text)
