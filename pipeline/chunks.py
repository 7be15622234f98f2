"""Writing one chunk of a zarr array straight to its file, as zarr would write it.

A sample's write is a handful of chunks; zarr's ``__setitem__`` spends more on its per-call path
(its event loop, a thread hop per codec) than the encoding costs. For the store's arrays
(the bytes codec, then zstd or nothing) the chunk's bytes are the same written here: the array's
own codecs on a chunk of the array's chunk shape, at the key zarr derives, and no file for a chunk
of the fill value alone (zarr's ``write_empty_chunks = false``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr
from numcodecs import Zstd
from zarr.codecs import BytesCodec, ZstdCodec


def _encoders(arr: zarr.Array):
    """(byte order, zstd or None) of an array coded as bytes [+ zstd], the store's only codecs."""
    codecs = arr.metadata.codecs
    if not (1 <= len(codecs) <= 2 and isinstance(codecs[0], BytesCodec)
            and all(isinstance(c, ZstdCodec) for c in codecs[1:])):
        raise ValueError(f"{arr.path}: codecs {codecs} are not the store's (bytes, then zstd or none)")
    order = "<" if codecs[0].endian is None or codecs[0].endian.value == "little" else ">"
    zstd = Zstd(level=codecs[1].level, checksum=codecs[1].checksum) if len(codecs) == 2 else None
    return order, zstd


def write_chunk(arr: zarr.Array, folder: Path, coords: tuple[int, ...], data: np.ndarray) -> None:
    """Writes ``data`` (exactly one chunk's shape, the edge chunks padded with the fill value) as
    chunk ``coords`` of the array stored in ``folder``."""
    chunk_shape = arr.metadata.chunk_grid.chunk_shape
    if tuple(data.shape) != tuple(chunk_shape):
        raise ValueError(f"a chunk of {arr.path} is {tuple(chunk_shape)}, got {data.shape}")
    order, zstd = _encoders(arr)
    path = Path(folder) / arr.metadata.encode_chunk_key(coords)
    fill = arr.metadata.fill_value
    if np.all(data == fill):
        path.unlink(missing_ok=True)
        return
    raw = np.ascontiguousarray(data, dtype=arr.dtype.newbyteorder(order)).tobytes()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(zstd.encode(raw) if zstd is not None else raw)
