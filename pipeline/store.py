"""The zarr schema of the visibility store: the one definition of the cache.

A store is a zarr v3 group (see data/README.md for the layout and a five-line reader):

- ``instantaneous`` int8 (N, Z, Y, X): the keyframe's visibility, 1 occupied / 0 unknown / -1 free;
- ``temporal`` uint8 (N, Z, Y, X): the temporal occupancy over the keyframe and its previous
  sweeps, encoded per ``attrs["temporal_encoding"]``:
  ``counts``: (hits << 4) | misses, lossless; log-odds = hits * hit + misses * miss (unclamped);
  ``quantized``: 0 unknown, else 1 + round(254 * (l - lo) / (hi - lo)) of the clamped log-odds l
  in [lo, hi] (error at most (hi - lo) / 508, 0.011 for OctoMap's clamping);
- ``status`` int8 (N,): 0 pending, 1 complete, -1 bad input (skipped); written last per sample;
- ``nonfinite`` int32 (N,): non-finite points dropped per sample;
- ``index/``: the per-sample records of :class:`~wysiwyg.pipeline.nuscenes_index.SampleIndex`;
- ``object_points`` and ``objects/``: the object database (train split, ``attrs["objects"]``),
  written by each sample's job with its volumes, see :mod:`wysiwyg.pipeline.objects`.

Volumes are chunked one sample per chunk and compressed with zstd. Every per-sample array has
one-sample chunks, so that workers write their own samples without touching anyone else's; a
sample's status is written last, so a sample is complete with all of its arrays or not at all.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from importlib.metadata import version as package_version
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np
import zarr
from wysiwyg.pipeline import objects
from wysiwyg.pipeline.chunks import read_rows, write_chunk
from wysiwyg.pipeline.classes import DETECTION_CLASSES
from wysiwyg.pipeline.config import COUNT_BITS, COUNTS_MAX_SWEEPS, Grid, LogOddsConfig, SweepConfig
from wysiwyg.pipeline.nuscenes_index import Boxes, SampleIndex
from wysiwyg.pipeline.raycast import TemporalCounts
from zarr.codecs import ZstdCodec

STORE_FORMAT = 2  # 2: the object database written per sample, no join
PENDING, COMPLETE, BAD = 0, 1, -1
# zstd's level 1: a sixth faster than level 3 on the volumes and no larger (they are mostly
# unknown voxels); a store made at another level is read and resumed at its own
COMPRESSOR = ZstdCodec(level=1)


class StoreError(ValueError):
    """A store that cannot be used as asked; the message says how to fix it."""


@dataclass(frozen=True)
class StoreSpec:
    """What a store is made from; a store made otherwise is refused on resume."""

    grid: Grid
    sweeps: SweepConfig
    logodds: LogOddsConfig
    dataroot: str
    version: str
    split: str
    objects: bool = False  # holds the object database
    config_name: str = ""  # the config it was made with (for messages; not compared)

    @property
    def temporal_encoding(self) -> str:
        return "quantized" if self.logodds.clamp else "counts"

    def attrs(self) -> dict[str, Any]:
        return {
            "grid": dataclasses.asdict(self.grid),
            "sweeps": dataclasses.asdict(self.sweeps),
            "logodds": dataclasses.asdict(self.logodds),
            "dataroot": self.dataroot,
            "version": self.version,
            "split": self.split,
            "objects": self.objects,
            "config_name": self.config_name,
            "temporal_encoding": self.temporal_encoding,
        }

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> StoreSpec:
        return cls(Grid(**attrs["grid"]), SweepConfig(**attrs["sweeps"]), LogOddsConfig(**attrs["logodds"]),
                   attrs["dataroot"], attrs["version"], attrs["split"], bool(attrs.get("objects", False)),
                   str(attrs.get("config_name", "")))


HIT_STEP = 1 << COUNT_BITS  # what one hit adds to a code, and one miss
MISS_STEP = 1


def decode_counts(codes: np.ndarray) -> TemporalCounts:
    """The hits and misses of uint8 codes of the unclamped rule."""
    return TemporalCounts(codes >> COUNT_BITS, codes & ((1 << COUNT_BITS) - 1))


def encode_counts(counts: TemporalCounts) -> np.ndarray:
    """uint8 temporal volume of the unclamped rule: (hits << 4) | misses, lossless."""
    if counts.hits.max(initial=0) >= 1 << COUNT_BITS or counts.misses.max(initial=0) >= 1 << COUNT_BITS:
        raise StoreError(f"more than {COUNTS_MAX_SWEEPS} sweeps per sample do not fit the counts encoding; "
                         "lower n_sweeps")
    return (counts.hits << COUNT_BITS) | counts.misses


def encode_clamped(logodds: np.ndarray, known: np.ndarray, cfg: LogOddsConfig) -> np.ndarray:
    """uint8 temporal volume of the clamped rule: 0 unknown, else 254 steps over [lo, hi]."""
    lo, hi = np.float32(cfg.clamp_min), np.float32(cfg.clamp_max)
    q = 1 + np.rint(254 * (np.clip(logodds, lo, hi) - lo) / (hi - lo))
    return np.where(known, q, 0).astype(np.uint8)


def decode_logodds(temporal: np.ndarray, logodds: LogOddsConfig) -> np.ndarray:
    """float32 log-odds from a stored temporal volume (0 where unknown)."""
    if not logodds.clamp:
        counts = decode_counts(temporal)
        return counts.hits.astype(np.float32) * np.float32(logodds.hit) \
            + counts.misses.astype(np.float32) * np.float32(logodds.miss)
    lo, hi = np.float32(logodds.clamp_min), np.float32(logodds.clamp_max)
    values = lo + (temporal.astype(np.float32) - 1) * (hi - lo) / 254
    return np.where(temporal > 0, values, 0).astype(np.float32)


def probability_table(logodds: LogOddsConfig) -> np.ndarray:
    """(256,) float32: sigmoid of the log-odds each stored temporal code stands for (unknown 0.5),
    so that a volume's P(occupied) is one lookup per voxel."""
    codes = np.arange(256, dtype=np.uint8)
    return (1.0 / (1.0 + np.exp(-decode_logodds(codes, logodds)))).astype(np.float32)


@nb.njit(cache=True, nogil=True)
def _lookup(table, codes, out):
    for i in range(codes.size):
        out[i] = table[codes[i]]


def lookup(table: np.ndarray, codes: np.ndarray) -> np.ndarray:
    """table[codes] for a uint8 volume (a numba loop: numpy's fancy indexing is slower on 5 M voxels)."""
    out = np.empty(np.shape(codes), table.dtype)
    lookup_into(table, codes, out)
    return out


def lookup_into(table: np.ndarray, codes: np.ndarray, out: np.ndarray) -> None:
    """:func:`lookup` written into out (C-contiguous, of table's dtype and codes' size), so that a
    batch's volume is made where it is sent from."""
    codes = np.ascontiguousarray(codes, np.uint8)
    if out.dtype != table.dtype or out.size != codes.size or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous {table.dtype} array of {codes.size} values, "
                         f"got {out.dtype} {out.shape}")
    _lookup(table, codes.reshape(-1), out.reshape(-1))


_INDEX_ARRAYS = ("token", "scene", "timestamp", "lidar_to_ego", "ego_to_global", "sweep_count", "sweep_path",
                 "sweep_transform", "sweep_dt", "box_offsets")
_BOX_ARRAYS = tuple(Boxes.__dataclass_fields__)


def _write_array(group: zarr.Group, name: str, data: np.ndarray) -> None:
    data = np.asarray(data)
    if data.dtype.kind in "UO":
        arr = group.create_array(name, shape=data.shape, dtype=str, chunks=data.shape or (1,))
        if data.size:
            arr[...] = data.astype(object)
    else:
        arr = group.create_array(name, shape=data.shape, dtype=data.dtype,
                                 chunks=tuple(max(1, s) for s in data.shape), compressors=COMPRESSOR)
        if data.size:
            arr[...] = data


class VisibilityStore:
    """A visibility store on disk. Open with :meth:`create` or :meth:`open`."""

    def __init__(self, path: Path, group: zarr.Group) -> None:
        self.path = Path(path)
        self.group = group
        self._index: SampleIndex | None = None
        self._nodes: dict[str, zarr.Array | zarr.Group] = {}

    def node(self, name: str) -> zarr.Array | zarr.Group:
        """The store's array or group of that name, opened once (each ``group[name]`` reads its
        metadata from disk again)."""
        if name not in self._nodes:
            self._nodes[name] = self.group[name]
        return self._nodes[name]

    @classmethod
    def create(cls, path: Path, spec: StoreSpec, index: SampleIndex) -> VisibilityStore:
        path = Path(path)
        group = zarr.open_group(str(path), mode="w", zarr_format=3)
        group.attrs.update({"wysiwyg_store_format": STORE_FORMAT,
                            "software_version": package_version("wysiwyg"),
                            "classes": list(DETECTION_CLASSES), "bad_samples": {}, **spec.attrs()})
        n = len(index)
        shape = (n, *spec.grid.shape)
        group.create_array("instantaneous", shape=shape, dtype="int8", chunks=(1, *spec.grid.shape),
                           compressors=COMPRESSOR, fill_value=0)
        group.create_array("temporal", shape=shape, dtype="uint8", chunks=(1, *spec.grid.shape),
                           compressors=COMPRESSOR, fill_value=0)
        group.create_array("status", shape=(n,), dtype="int8", chunks=(1,), fill_value=PENDING)
        group.create_array("nonfinite", shape=(n,), dtype="int32", chunks=(1,), fill_value=0)
        if spec.objects:
            objects.create_arrays(group, n, int(np.diff(index.box_offsets).max(initial=0)))
        idx = group.create_group("index")
        for name in _INDEX_ARRAYS:
            _write_array(idx, name, getattr(index, name))
        for name in _BOX_ARRAYS:
            _write_array(idx, f"box_{name}" if name != "box" else "box", getattr(index.boxes_all, name))
        store = cls(path, group)
        store._index = index
        return store

    @classmethod
    def open(cls, path: Path, mode: str = "r") -> VisibilityStore:
        path = Path(path)
        if not (path / "zarr.json").exists():
            raise StoreError(f"no visibility store at {path}: run `wysiwyg preprocess` first (or pass --store)")
        group = zarr.open_group(str(path), mode=mode)
        found = group.attrs.get("wysiwyg_store_format")
        if found != STORE_FORMAT:
            raise StoreError(f"{path} is a store of format {found}, this version reads format {STORE_FORMAT}: "
                             "preprocess again with --overwrite")
        return cls(path, group)

    @property
    def spec(self) -> StoreSpec:
        return StoreSpec.from_attrs(dict(self.group.attrs))

    @functools.cached_property
    def holds_objects(self) -> bool:
        """Whether the store holds the object database (train split)."""
        return self.spec.objects

    def check_compatible(self, spec: StoreSpec) -> None:
        """Refuses a store made with another grid, sweeps, log-odds rule or dataset."""
        mine = self.spec
        for field in ("grid", "sweeps", "logodds", "dataroot", "version", "split", "objects"):
            if getattr(mine, field) != getattr(spec, field):
                raise StoreError(
                    f"{self.path} was made with another {field} ({getattr(mine, field)}, asked for "
                    f"{getattr(spec, field)}); pass another --store, or --overwrite to replace it")

    def rebuild_command(self) -> str:
        """The command that makes this store again from its dataset."""
        spec = self.spec
        config = f" --config {spec.config_name}" if spec.config_name else ""
        return (f"wysiwyg preprocess --split {spec.split} --dataroot {spec.dataroot}{config} "
                f"--store {self.path} --overwrite")

    @property
    def index(self) -> SampleIndex:
        if self._index is None:
            g = self.group["index"]
            read = {name: g[name][...] for name in _INDEX_ARRAYS}
            boxes = Boxes(**{name: g["box" if name == "box" else f"box_{name}"][...] for name in _BOX_ARRAYS})
            for name in ("token", "scene"):
                read[name] = read[name].astype(str)
            # the strings that grow with the dataset as ASCII bytes (1 byte a character, not 4)
            read["sweep_path"] = read["sweep_path"].astype(str).astype(np.bytes_)
            boxes = dataclasses.replace(boxes, attribute=boxes.attribute.astype(str).astype(np.bytes_),
                                        token=boxes.token.astype(str).astype(np.bytes_))
            self._index = SampleIndex(**read, boxes_all=boxes)
        return self._index

    def __len__(self) -> int:
        return int(self.group["status"].shape[0])

    def status(self) -> np.ndarray:
        """(N,) int8 each sample's PENDING, COMPLETE or BAD."""
        return read_rows(self.node("status"), self.path / "status")

    def nonfinite(self) -> np.ndarray:
        """(N,) int32 the non-finite points dropped from each sample."""
        return read_rows(self.node("nonfinite"), self.path / "nonfinite")

    def write_sample(self, i: int, instantaneous: np.ndarray, temporal: np.ndarray, nonfinite: int,
                     sample_objects: objects.SampleObjects | None = None) -> None:
        """Writes one sample's volumes (and objects), then marks it complete (so a killed write is
        redone); each chunk straight to its file (:func:`chunks.write_chunk`: zarr's bytes)."""
        if self.holds_objects and sample_objects is None:
            raise StoreError(f"{self.path} holds an object database: sample {i} needs its objects")
        # a sample written again (a task retried after its worker died) is not complete until its
        # last chunk is back: a kill in between leaves it to be redone, not half-written and marked
        write_chunk(self.node("status").metadata, self.path / "status", (i,), np.array([PENDING], np.int8))
        if self.holds_objects:
            objects.write_sample(self.node(objects.COUNTS_ARRAY).metadata, self.path, i, sample_objects)
        for name, volume in (("instantaneous", instantaneous), ("temporal", temporal)):
            write_chunk(self.node(name).metadata, self.path / name, (i, 0, 0, 0), volume[None])
        write_chunk(self.node("nonfinite").metadata, self.path / "nonfinite", (i,), np.array([nonfinite], np.int32))
        write_chunk(self.node("status").metadata, self.path / "status", (i,), np.array([COMPLETE], np.int8))

    def mark_bad(self, i: int) -> None:
        self.node("status")[i] = BAD

    def record_bad(self, reasons: dict[str, str]) -> None:
        """Client only: remembers why samples were skipped."""
        bad = dict(self.group.attrs.get("bad_samples", {}))
        bad.update(reasons)
        self.group.attrs["bad_samples"] = bad

    def instantaneous(self, i: int) -> np.ndarray:
        return self.node("instantaneous")[i]

    def temporal_raw(self, i: int) -> np.ndarray:
        return self.node("temporal")[i]

    def logodds(self, i: int) -> np.ndarray:
        return decode_logodds(self.temporal_raw(i), self.spec.logodds)

    def probability(self, i: int) -> np.ndarray:
        """float32 (Z, Y, X) sigmoid(log-odds) of sample i, the network's visibility input."""
        return lookup(probability_table(self.spec.logodds), self.temporal_raw(i))

    def codes(self, i: int) -> np.ndarray:
        """The coded hit and miss counts of a sample, uint8 (hits << 4) | misses (the unclamped
        ``counts`` encoding only)."""
        if self.spec.logodds.clamp:
            raise StoreError(f"{self.path} stores clamped log-odds, not counts: the online pass needs the "
                             "unclamped rule (use the full recompute)")
        return self.temporal_raw(i)

    def known(self, i: int) -> np.ndarray:
        return self.temporal_raw(i) > 0

    def bytes_per_sample(self) -> dict[str, float]:
        """Stored (compressed) bytes per complete sample of each volume."""
        out = {}
        done = max(1, int((self.status() == COMPLETE).sum()))
        for name in ("instantaneous", "temporal"):
            files = [p for p in (self.path / name).rglob("*") if p.is_file() and p.name != "zarr.json"]
            out[name] = sum(p.stat().st_size for p in files) / done
        return out
