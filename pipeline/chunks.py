"""Writing zarr arrays' chunks and metadata straight to their files, as zarr would write them,
and reading the store's per-sample records back the same way.

A sample's write is a handful of chunks and one new array; zarr's ``__setitem__`` and
``create_array`` spend more on their per-call path (the event loop, a thread hop per codec or
store call) than the encoding costs. For the store's arrays (the bytes codec, then zstd or
nothing) the bytes are the same written here: the array's own codecs on a chunk of the array's
chunk shape, at the key zarr derives, no file for a chunk of the fill value alone (zarr's
``write_empty_chunks = false``), and the metadata document zarr writes for the array.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import zarr
from numcodecs import Zstd
from zarr.codecs import BytesCodec, ZstdCodec
from zarr.core.buffer import default_buffer_prototype
from zarr.core.metadata.v3 import ArrayV3Metadata


def _encoders(meta: ArrayV3Metadata):
    """(byte order, zstd or None) of an array coded as bytes [+ zstd], the store's only codecs."""
    codecs = meta.codecs
    if not (1 <= len(codecs) <= 2 and isinstance(codecs[0], BytesCodec)
            and all(isinstance(c, ZstdCodec) for c in codecs[1:])):
        raise ValueError(f"codecs {codecs} are not the store's (bytes, then zstd or none)")
    order = "<" if codecs[0].endian is None or codecs[0].endian.value == "little" else ">"
    zstd = Zstd(level=codecs[1].level, checksum=codecs[1].checksum) if len(codecs) == 2 else None
    return order, zstd


def _write_file(path: Path, data) -> None:
    """Writes a file whole or not at all, as zarr's local store does: into a temporary file beside
    it, then renamed over it, so a kill mid-write leaves the old file or none, never a cut chunk
    that the next run cannot decode. Its folder is made on the first chunk there (a mkdir per
    chunk costs more)."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.partial")
    try:
        tmp.write_bytes(data)
    except FileNotFoundError:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_bytes(data)
    os.replace(tmp, path)


FILL_BLOCK = 1 << 16  # elements compared at a time by _all_fill


def _all_fill(data: np.ndarray, fill) -> bool:
    """Whether every element of ``data`` is ``fill``, a block at a time, so that a chunk that is
    not (nearly every one) is known after its first blocks, without a comparison of the whole
    (5 MB of booleans for a volume)."""
    flat = data.reshape(-1)
    return all(np.all(flat[start:start + FILL_BLOCK] == fill) for start in range(0, flat.size, FILL_BLOCK))


def write_chunk(meta: ArrayV3Metadata, folder: Path, coords: tuple[int, ...], data: np.ndarray) -> None:
    """Writes ``data`` (exactly one chunk's shape, the edge chunks padded with the fill value) as
    chunk ``coords`` of the array of metadata ``meta`` stored in ``folder``."""
    chunk_shape = meta.chunk_grid.chunk_shape
    if tuple(data.shape) != tuple(chunk_shape):
        raise ValueError(f"a chunk of {folder} is {tuple(chunk_shape)}, got {data.shape}")
    order, zstd = _encoders(meta)
    path = Path(folder) / meta.encode_chunk_key(coords)
    if _all_fill(data, meta.fill_value):
        path.unlink(missing_ok=True)
        return
    raw = np.ascontiguousarray(data, dtype=meta.dtype.to_native_dtype().newbyteorder(order))
    _write_file(path, zstd.encode(raw) if zstd is not None else raw.data)


def write_array(like: ArrayV3Metadata, folder: Path, shape: tuple[int, ...]) -> ArrayV3Metadata:
    """Makes ``folder`` an empty array of ``like``'s kind (data type, chunks, codecs) and
    ``shape``, replacing what was there, as ``create_array(..., overwrite=True)`` does; returns
    its metadata, for :func:`write_chunk`."""
    meta, folder = like.update_shape(shape), Path(folder)
    if folder.exists():
        shutil.rmtree(folder)
    document = meta.to_buffer_dict(default_buffer_prototype())["zarr.json"].to_bytes()
    _write_file(folder / "zarr.json", document)
    return meta


def read_chunk(meta: ArrayV3Metadata, folder: Path, coords: tuple[int, ...], encoders=None) -> np.ndarray:
    """Chunk ``coords`` of the array of metadata ``meta`` stored in ``folder``, decoded by the
    array's own codecs (the fill value where no file was written); ``encoders`` is
    ``_encoders(meta)`` when the caller has it."""
    order, zstd = encoders or _encoders(meta)
    chunk_shape = tuple(meta.chunk_grid.chunk_shape)
    dtype = meta.dtype.to_native_dtype()
    try:
        raw = (Path(folder) / meta.encode_chunk_key(coords)).read_bytes()
    except FileNotFoundError:
        return np.full(chunk_shape, meta.fill_value, dtype)
    data = zstd.decode(raw) if zstd is not None else raw
    if len(data) != int(np.prod(chunk_shape)) * dtype.itemsize:
        raise ValueError(f"{folder}: chunk {coords} holds {len(data)} bytes, not a chunk of {chunk_shape} {dtype}")
    return np.frombuffer(data, dtype.newbyteorder(order)).reshape(chunk_shape).astype(dtype, copy=False)


def read_rows(arr: zarr.Array, folder: Path) -> np.ndarray:
    """The whole of an array stored in ``folder``. One chunked a row a chunk (the store's
    per-sample records) is read chunk after chunk here, a tenth of zarr's time for tens of
    thousands of small chunks; any other, and one with other codecs, through zarr."""
    meta = arr.metadata
    if not isinstance(meta, ArrayV3Metadata):
        return arr[...]
    try:
        encoders = _encoders(meta)
    except ValueError:
        return arr[...]
    shape, chunk_shape = tuple(meta.shape), tuple(meta.chunk_grid.chunk_shape)
    if chunk_shape[0] != 1 or chunk_shape[1:] != shape[1:]:
        return arr[...]
    out = np.empty(shape, meta.dtype.to_native_dtype())
    rest = (0,) * (len(shape) - 1)
    for i in range(shape[0]):
        out[i] = read_chunk(meta, folder, (i, *rest), encoders)[0]
    return out
