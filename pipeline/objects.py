"""The object database: the points of each annotated object, for object augmentation.

Per annotated box with at least one point: the points of the keyframe and its sweeps that lie in
it, in the keyframe lidar frame with their time lag (x, y, z, intensity, dt). A moving object is
cropped per sweep with that sweep's box (the keyframe box moved back along its velocity by dt);
a static one from the merged cloud with the keyframe box (the split the authors' released code
makes when it builds its database).

It lives in the visibility store and is written by the same job that writes a sample's volumes,
before the sample is marked complete, so there is nothing to join and nothing to lose on a
rerun or a kill:

- ``object_points`` int32 (N, M), one-sample chunks: per box of the sample (in the index's box
  order, M the most boxes of any sample), how many of its points the database holds (0: none);
- ``objects/<i>`` float32 (P_i, 5): sample i's objects' points, box after box in that order,
  chunked by rows and stored uncompressed, so that one object is read without the rest of its
  sample: its rows are a byte range of one or two chunk files (zstd saves a third of the bytes,
  but the loader would decode a whole chunk for an object's rows; figures: bench/README.md).

An object is named by (sample, box number); its box, velocity, label and token are the index's.
Reading the database (:class:`ObjectDatabase`) keeps that small index in memory and reads the
points of the objects chosen for pasting on demand.
"""

from __future__ import annotations

import asyncio
import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numba as nb
import numcodecs
import numpy as np
import zarr
from wysiwyg.pipeline.chunks import read_rows, write_array, write_chunk
from wysiwyg.pipeline.nuscenes_index import Boxes, SampleIndex
from wysiwyg.pipeline.sweeps import SampleSweeps
from zarr.core.metadata.v3 import ArrayV3Metadata
from zarr.core.sync import sync

MOVING_SPEED = 0.5  # m/s: above it an object is cropped per sweep
COUNTS_ARRAY = "object_points"
POINTS_GROUP = "objects"
ROWS_PER_CHUNK = 4096  # points per chunk of a sample's object points (80 KB)
ROW_BYTES = 5 * 4
OPEN_ARRAYS = 1024  # sample arrays the database keeps open
# The layout write_sample gives a sample's array, in the Zarr v3 format's own terms, less its codecs:
# the chunk files of such an array are read directly (see ObjectDatabase.points_of), uncompressed
# (as write_sample writes them) or zstd-compressed (the store's other codec)
DIRECT_LAYOUT = {
    "data_type": "float32",
    "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [ROWS_PER_CHUNK, 5]}},
    "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
    "fill_value": 0.0,
    "storage_transformers": [],
}


class ObjectDatabaseError(ValueError):
    """A store whose object database cannot be used; the message says how to rebuild it."""


@dataclass(frozen=True)
class SampleObjects:
    """The database objects of one sample."""

    points: np.ndarray  # (P, 5) float32: x, y, z, intensity, dt; box after box
    num_points: np.ndarray  # (B,) int32: per box of the sample, its points in ``points``


def points_in_box(points: np.ndarray, box: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Mask (N,) of the points (N, >=3) inside an oriented box (x, y, z, w, l, h, yaw)."""
    c, s = np.cos(box[6]), np.sin(box[6])
    d = points[:, :3] - box[:3]
    along = c * d[:, 0] + s * d[:, 1]
    across = -s * d[:, 0] + c * d[:, 1]
    return ((np.abs(along) <= box[4] / 2 + margin) & (np.abs(across) <= box[3] / 2 + margin)
            & (np.abs(d[:, 2]) <= box[5] / 2 + margin))


@nb.njit(cache=True, nogil=True, inline="always")
def _inside(x, y, z, cx, cy, cz, half_w, half_l, half_h, c, s):
    """points_in_box's test of one point (float32 coordinates, float64 arithmetic, as numpy's
    promotion does it), without branches: the crop's tests fail too often for a branch to be
    predicted."""
    dx, dy = x - cx, y - cy
    return (abs(z - cz) <= half_h) & (abs(c * dx + s * dy) <= half_l) & (abs(-s * dx + c * dy) <= half_w)


CROP_CELL = 1.0  # m: the BEV bins of the crop; a box tests the points of the bins its footprint crosses
CROP_MARGIN = 1e-3  # m: the footprint grown by this much before its bins are listed, far above rounding
MAX_CROP_BINS = 1 << 22  # boxes spread wider than this many bins get coarser bins


@nb.njit(cache=True, nogil=True, inline="always")
def _edge_x(x1, y1, x2, y2, ya, yb, lo, hi):
    """lo, hi widened by the x of the segment (x1, y1)-(x2, y2) within ya <= y <= yb, as far as
    its first end (when inside the strip) and its crossings of the strip's two lines reach."""
    if ya <= y1 <= yb:
        lo, hi = min(lo, x1), max(hi, x1)
    if (y1 < ya) != (y2 < ya):
        x = x1 + (ya - y1) * (x2 - x1) / (y2 - y1)
        lo, hi = min(lo, x), max(hi, x)
    if (y1 < yb) != (y2 < yb):
        x = x1 + (yb - y1) * (x2 - x1) / (y2 - y1)
        lo, hi = min(lo, x), max(hi, x)
    return lo, hi


@nb.njit(cache=True, nogil=True, inline="always")
def _strip_x_range(cx, cy, c, s, half_l, half_w, ya, yb):
    """The x extent (lo, hi) of a rotated rectangle (centre, heading (c, s), half length along it,
    half width across it) within the strip ya <= y <= yb; lo > hi when they do not meet. A convex
    polygon's part in a strip reaches no further than its corners inside and its edges' crossings."""
    ax, ay = half_l * c, half_l * s
    bx, by = -half_w * s, half_w * c
    x1, y1, x2, y2 = cx + ax + bx, cy + ay + by, cx + ax - bx, cy + ay - by
    x3, y3, x4, y4 = cx - ax - bx, cy - ay - by, cx - ax + bx, cy - ay + by
    lo, hi = _edge_x(x1, y1, x2, y2, ya, yb, np.inf, -np.inf)
    lo, hi = _edge_x(x2, y2, x3, y3, ya, yb, lo, hi)
    lo, hi = _edge_x(x3, y3, x4, y4, ya, yb, lo, hi)
    return _edge_x(x4, y4, x1, y1, ya, yb, lo, hi)


@nb.njit(cache=True, nogil=True)
def _in_moving_boxes(points, starts, dts, boxes, velocity):
    """The points (N, C >= 3) inside each box (K, 7) as CSR: box j's are idx[ptr[j]:ptr[j + 1]], in
    point order, and rows[ptr[j]:ptr[j + 1]] their rows (float32 (P, C): points[idx]). The points
    come in G sweeps, sweep g the rows starts[g]:starts[g + 1], dts[g] s older than the keyframe;
    in sweep g box j stands where it was then, its centre moved back by velocity[j] (K, 2) x dts[g]
    (a zero velocity: where it is).

    Each box lists, per sweep and per row of a BEV grid, the run of bins its footprint crosses
    (grown by CROP_MARGIN, so that rounding at a bin's edge cannot drop a point). The points of the
    bins some run covers are picked in one pass and binned (a stable counting sort, coordinates
    copied bin after bin); each box then tests the points of its runs by points_in_box's test."""
    n, k, groups = points.shape[0], boxes.shape[0], dts.shape[0]
    ptr = np.zeros(k + 1, dtype=np.int64)
    if k == 0 or n == 0:
        return ptr, np.empty(0, dtype=np.int64), np.empty((0, points.shape[1]), dtype=np.float32)
    radius = 0.5 * np.sqrt(boxes[:, 3] ** 2 + boxes[:, 4] ** 2)
    centre = np.empty((k, groups, 2), dtype=np.float64)  # where box j stood in sweep g
    x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
    for j in range(k):
        for g in range(groups):
            cx, cy = boxes[j, 0] - velocity[j, 0] * dts[g], boxes[j, 1] - velocity[j, 1] * dts[g]
            centre[j, g, 0], centre[j, g, 1] = cx, cy
            x0, x1 = min(x0, cx - radius[j]), max(x1, cx + radius[j])
            y0, y1 = min(y0, cy - radius[j]), max(y1, cy + radius[j])
    cell = CROP_CELL
    x0, y0, x1, y1 = x0 - cell, y0 - cell, x1 + cell, y1 + cell
    nx, ny = int((x1 - x0) / cell) + 1, int((y1 - y0) / cell) + 1
    while nx * ny * groups > MAX_CROP_BINS:
        cell *= 2.0
        nx, ny = int((x1 - x0) / cell) + 1, int((y1 - y0) / cell) + 1
    bins = nx * ny
    inv_cell = 1.0 / cell
    # the runs: box j in sweep g crosses bins run_lo[r]..run_hi[r] (grid row and sweep included) for
    # r in run_at[j, g]..run_at[j, g + 1]; a point's bin is computed as these bounds are, by the
    # same monotone arithmetic, so a point inside the footprint falls in one of its runs
    half_l, half_w = 0.5 * boxes[:, 4] + CROP_MARGIN, 0.5 * boxes[:, 3] + CROP_MARGIN
    cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    most = 0  # rows a footprint spans: at most its extent in bins and two, one more against rounding
    for j in range(k):
        most += groups * (int(2 * (abs(sin[j]) * half_l[j] + abs(cos[j]) * half_w[j]) * inv_cell) + 3)
    run_lo = np.empty(most, dtype=np.int64)
    run_hi = np.empty(most, dtype=np.int64)
    run_at = np.zeros((k, groups + 1), dtype=np.int64)
    wanted = np.zeros(bins * groups + 1, dtype=np.bool_)  # the last one: off the grid
    r = 0
    for j in range(k):
        half_y = abs(sin[j]) * half_l[j] + abs(cos[j]) * half_w[j]  # the footprint's half extent in y
        run_at[j, 0] = r
        for g in range(groups):
            cx, cy = centre[j, g, 0], centre[j, g, 1]
            for row in range(max(0, int((cy - half_y - y0) * inv_cell)),
                             min(ny - 1, int((cy + half_y - y0) * inv_cell)) + 1):
                ya = y0 + row * cell - CROP_MARGIN
                lo, hi = _strip_x_range(cx, cy, cos[j], sin[j], half_l[j], half_w[j], ya, ya + cell + 2 * CROP_MARGIN)
                if lo <= hi:
                    first = g * bins + row * nx
                    run_lo[r] = first + max(0, int((lo - x0) * inv_cell))
                    run_hi[r] = first + min(nx - 1, int((hi - x0) * inv_cell))
                    wanted[run_lo[r]:run_hi[r] + 1] = True
                    r += 1
            run_at[j, g + 1] = r
    # the points of wanted bins, in point order, as ranks into `picked`; one branch-free pass (the
    # loop runs over every point, the sweep found as it goes, which compiles to faster code than
    # a loop per sweep)
    picked = np.empty(n, dtype=np.int32)
    picked_bin = np.empty(n, dtype=np.int32)
    off_grid = bins * groups
    m, g, base, sweep_end = 0, 0, 0, starts[1]
    for i in range(n):
        while i >= sweep_end:
            g += 1
            base, sweep_end = g * bins, starts[g + 1]
        fx, fy = (points[i, 0] - x0) * inv_cell, (points[i, 1] - y0) * inv_cell
        on_grid = (fx >= 0) & (fx < nx) & (fy >= 0) & (fy < ny)  # NaN fails every comparison
        b = base + int(fy) * nx + int(fx) if on_grid else off_grid
        picked[m] = i
        picked_bin[m] = b
        m += wanted[b]
    start = np.zeros(bins * groups + 1, dtype=np.int32)
    for u in range(m):
        start[picked_bin[u] + 1] += 1
    for b in range(bins * groups):
        start[b + 1] += start[b]
    rank = np.empty(m, dtype=np.int32)  # bin after bin, each bin in point order
    xyz = np.empty((m, 3), dtype=points.dtype)
    fill = start[:-1].copy()
    for u in range(m):
        q, i = fill[picked_bin[u]], picked[u]
        rank[q] = u
        xyz[q, 0], xyz[q, 1], xyz[q, 2] = points[i, 0], points[i, 1], points[i, 2]
        fill[picked_bin[u]] = q + 1
    # room for every candidate (each run's points are one run of the binned), so the tests never
    # grow the list
    room = 0
    for q in range(r):
        room += start[run_hi[q] + 1] - start[run_lo[q]]
    hits = np.empty(room, dtype=np.int32)  # ranks, box after box, each box's in the bins' order
    t = 0
    for j in range(k):
        c, s, cz = cos[j], sin[j], boxes[j, 2]
        hw, hl, hh = boxes[j, 3] / 2, boxes[j, 4] / 2, boxes[j, 5] / 2
        for g in range(groups):
            cx, cy = centre[j, g, 0], centre[j, g, 1]
            for q in range(run_at[j, g], run_at[j, g + 1]):
                for v in range(start[run_lo[q]], start[run_hi[q] + 1]):
                    hits[t] = rank[v]  # kept when inside: the next hit overwrites it otherwise
                    t += _inside(xyz[v, 0], xyz[v, 1], xyz[v, 2], cx, cy, cz, hw, hl, hh, c, s)
        ptr[j + 1] = t
    # back into point order within each box: one stable counting sort of all the hits by rank,
    # then each hit to its box's next slot (sorting each box's list alone cost more)
    box_of = np.empty(t, dtype=np.int32)
    for j in range(k):
        box_of[ptr[j]:ptr[j + 1]] = j
    at = np.zeros(m + 1, dtype=np.int32)
    for u in range(t):
        at[hits[u] + 1] += 1
    for u in range(m):
        at[u + 1] += at[u]
    by_rank = np.empty(t, dtype=np.int32)  # hit numbers in point order
    for u in range(t):
        by_rank[at[hits[u]]] = u
        at[hits[u]] += 1
    idx = np.empty(t, dtype=np.int64)
    rows = np.empty((t, points.shape[1]), dtype=np.float32)
    fill = ptr[:-1].copy()
    for v in range(t):  # the points read in point order, each row to its box's next slot
        u = by_rank[v]
        i, w = picked[hits[u]], fill[box_of[u]]
        idx[w] = i
        for col in range(points.shape[1]):
            rows[w, col] = points[i, col]
        fill[box_of[u]] = w + 1
    return ptr, idx, rows


def extract_objects(sample: SampleSweeps, boxes: Boxes) -> SampleObjects:
    """Crops every box of one sample from its sweeps: a static box the points inside it in every
    sweep, a moving one (faster than MOVING_SPEED) in each sweep where it stood then."""
    merged = sample.merged()
    velocity = np.nan_to_num(boxes.velocity)
    moving = np.hypot(velocity[:, 0], velocity[:, 1]) > MOVING_SPEED
    starts = np.concatenate([[0], np.cumsum([len(p) for p in sample.points])]).astype(np.int64)
    ptr, _, rows = _in_moving_boxes(merged, starts, np.asarray(sample.dts, np.float64), boxes.box,
                                    np.where(moving[:, None], velocity, 0.0))
    return SampleObjects(rows, np.diff(ptr).astype(np.int32))


def create_arrays(root: zarr.Group, n_samples: int, max_boxes: int) -> None:
    """The database's arrays in a new store (empty: every sample's job fills its own row)."""
    root.create_array(COUNTS_ARRAY, shape=(n_samples, max(1, max_boxes)), dtype="int32",
                      chunks=(1, max(1, max_boxes)), fill_value=0)
    root.create_group(POINTS_GROUP)


@functools.cache
def _points_layout() -> ArrayV3Metadata:
    """The metadata zarr gives a sample's array of object points (its shape aside)."""
    return zarr.create_array(store=zarr.storage.MemoryStore(), shape=(1, 5), dtype="float32",
                             chunks=(ROWS_PER_CHUNK, 5), compressors=None).metadata


def write_sample(counts: ArrayV3Metadata, folder: Path, i: int, part: SampleObjects) -> None:
    """Worker side: sample i's objects (points first, then the counts that point at them), the
    array and its chunks straight to their files (``folder`` holds the store, ``counts`` is the
    metadata of its COUNTS_ARRAY)."""
    if len(part.points):
        array = folder / POINTS_GROUP / str(i)
        meta = write_array(_points_layout(), array, part.points.shape)
        for c in range(-(-len(part.points) // ROWS_PER_CHUNK)):
            chunk = part.points[c * ROWS_PER_CHUNK:(c + 1) * ROWS_PER_CHUNK]
            if len(chunk) < ROWS_PER_CHUNK:  # the edge chunk is stored whole, as zarr stores it
                chunk = np.concatenate([chunk, np.zeros((ROWS_PER_CHUNK - len(chunk), 5), np.float32)])
            write_chunk(meta, array, (c, 0), chunk)
    row = np.zeros(counts.chunk_grid.chunk_shape, np.int32)
    row[0, :len(part.num_points)] = part.num_points
    write_chunk(counts, folder / COUNTS_ARRAY, (i, 0), row)


def read_counts(root: zarr.Group, folder: Path) -> np.ndarray:
    """(N, M) the per-box point counts of every sample (N one-sample chunks; ``folder`` holds the
    store)."""
    return read_rows(root[COUNTS_ARRAY], Path(folder) / COUNTS_ARRAY)


def missing_samples(counts: np.ndarray, path: Path, samples: np.ndarray) -> np.ndarray:
    """Of the given samples, those whose counts (from :func:`read_counts`) name points that are
    not in the store at ``path``."""
    if not len(samples):
        return samples
    present = set(os.listdir(Path(path) / POINTS_GROUP)) if (Path(path) / POINTS_GROUP).is_dir() else set()
    has_points = counts[samples].sum(axis=1) > 0
    return np.asarray([i for i, h in zip(samples, has_points, strict=True) if h and str(i) not in present],
                      dtype=np.int64)


class ObjectDatabase:
    """The objects of a store: their index in memory, their points read on demand.

    Objects are numbered in (sample, box) order; per object ``label``, ``num_points``, ``sample``
    and ``row`` (its row in the index's boxes, which hold its box, velocity and token: 40 bytes an
    object, about 50 MB for nuScenes train).
    """

    def __init__(self, root: zarr.Group, index: SampleIndex, samples: np.ndarray, counts: np.ndarray) -> None:
        counts = counts.copy()
        counts[np.setdiff1d(np.arange(len(counts)), samples)] = 0  # pending or bad samples hold nothing
        sample, box_no = np.nonzero(counts > 0)  # row-major: sample order, then box order
        self.sample = sample.astype(np.int64)
        self.num_points = counts[sample, box_no].astype(np.int64)
        # where each object starts within its sample's points
        before = np.cumsum(counts, axis=1) - counts
        self.start = before[sample, box_no].astype(np.int64)
        self.row = (index.box_offsets[sample] + box_no).astype(np.int64)
        self._boxes = index.boxes_all
        self.label = self._boxes.label[self.row]
        self._group = root[POINTS_GROUP]
        self._open: dict = {}  # opened sample arrays (zarr AsyncArray)
        store = root.store
        self._folder = (Path(store.root) / self._group.path) if isinstance(store, zarr.storage.LocalStore) else None
        self._direct: dict[int, str | None] = {}  # per sample: how its chunk files are read directly
        self._zstd = numcodecs.Zstd()
        self._classes: dict[tuple[int, int], np.ndarray] = {}

    def of_class(self, label: int, min_points: int = 0) -> np.ndarray:
        """The objects of a class with at least min_points points (computed once per pair)."""
        key = (int(label), int(min_points))
        if key not in self._classes:
            self._classes[key] = np.flatnonzero((self.label == label) & (self.num_points >= min_points))
        return self._classes[key]

    def __len__(self) -> int:
        return int(self.sample.shape[0])

    def box(self, k) -> np.ndarray:
        """(7,) or (n, 7): the keyframe box of object(s) k."""
        return self._boxes.box[self.row[k]]

    def velocity(self, k) -> np.ndarray:
        """(2,) or (n, 2), NaN where unknown."""
        return self._boxes.velocity[self.row[k]]

    def token(self, k) -> str | np.ndarray:
        """The annotation token(s)."""
        tokens = np.asarray(self._boxes.token[self.row[k]]).astype(str)
        return str(tokens) if tokens.ndim == 0 else tokens

    async def _array(self, i: int):
        """Sample i's array of object points (AsyncArray), opened once (opening reads its metadata)."""
        if i not in self._open:
            if len(self._open) >= OPEN_ARRAYS:
                self._open.clear()
            path = f"{self._group.path}/{i}" if self._group.path else str(i)
            # the format given: zarr otherwise probes for version 2 metadata first
            self._open[i] = await zarr.api.asynchronous.open_array(store=self._group.store, path=path, mode="r",
                                                                   zarr_format=3)
        return self._open[i]

    def forget_open_arrays(self) -> None:
        """Closes the sample arrays kept open and forgets their layouts, so that the next reads
        open them again (benchmarks of a cold read)."""
        self._open.clear()
        self._direct.clear()

    def _direct_codec(self, i: int) -> str | None:
        """How sample i's chunk files are read directly: "raw" (uncompressed) or "zstd" where its
        array has DIRECT_LAYOUT with those codecs (read from its metadata file: a plain JSON read,
        not zarr's open); None (through zarr) for anything else."""
        if i not in self._direct:
            if len(self._direct) >= OPEN_ARRAYS:
                self._direct.clear()
            codec = None
            if self._folder is not None:
                try:
                    meta = json.loads((self._folder / str(i) / "zarr.json").read_text())
                    codecs = meta.get("codecs", [])
                    if (meta.get("zarr_format") == 3 and meta.get("node_type") == "array"
                            and len(meta.get("shape", ())) == 2 and meta["shape"][1] == 5
                            and all(meta.get(name) == value for name, value in DIRECT_LAYOUT.items())
                            and codecs[:1] == [{"name": "bytes", "configuration": {"endian": "little"}}]):
                        if len(codecs) == 1:
                            codec = "raw"
                        elif len(codecs) == 2 and codecs[1].get("name") == "zstd":
                            codec = "zstd"
                except (OSError, ValueError, KeyError, TypeError):
                    codec = None
            self._direct[i] = codec
        return self._direct[i]

    def _damaged(self, path: Path, size: int) -> ObjectDatabaseError:
        return ObjectDatabaseError(f"{path}: a chunk of {size} bytes where the array's metadata says "
                                   f"{ROWS_PER_CHUNK * ROW_BYTES}; the store is damaged, rebuild its object database")

    def _chunk(self, i: int, c: int) -> np.ndarray:
        """Chunk c of sample i's zstd-compressed array (ROWS_PER_CHUNK, 5), decoded as the Zarr v3
        codecs bytes (little endian) and zstd say; a chunk that was never written holds the fill value."""
        path = self._folder / str(i) / "c" / str(c) / "0"
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            return np.zeros((ROWS_PER_CHUNK, 5), np.float32)
        data = self._zstd.decode(raw)
        if len(data) != ROWS_PER_CHUNK * ROW_BYTES:
            raise self._damaged(path, len(data))
        return np.frombuffer(data, dtype="<f4").reshape(ROWS_PER_CHUNK, 5)

    def _raw_rows(self, i: int, start: int, n: int) -> np.ndarray:
        """Rows start:start + n of sample i's uncompressed array: of each chunk file they span,
        the bytes that hold them (a chunk that was never written holds the fill value)."""
        out = np.zeros((n, 5), "<f4")  # the format's byte order
        flat = out.reshape(-1).view(np.uint8)
        row = start
        while row < start + n:
            c, offset = divmod(row, ROWS_PER_CHUNK)
            take = min(start + n - row, ROWS_PER_CHUNK - offset)
            path = self._folder / str(i) / "c" / str(c) / "0"
            try:
                fd = os.open(path, os.O_RDONLY)
            except FileNotFoundError:
                row += take
                continue
            try:
                size = os.fstat(fd).st_size
                if size != ROWS_PER_CHUNK * ROW_BYTES:
                    raise self._damaged(path, size)
                at = (row - start) * ROW_BYTES
                os.preadv(fd, [memoryview(flat[at:at + take * ROW_BYTES])], offset * ROW_BYTES)
            finally:
                os.close(fd)
            row += take
        return out.astype(np.float32, copy=False)

    def points_of(self, ks) -> list[np.ndarray]:
        """(n, 5) float32 points of each object in ks, reading only the bytes that hold them.
        Through zarr most of a read's cost is zarr's own asynchronous machinery (a sync round trip,
        a thread per file read and per decode); so a sample's array of the layout write_sample
        gives it (checked on its metadata) has its chunk files read here as the Zarr v3 format
        defines them: of an uncompressed one the object's byte range, of a zstd one whole chunks
        decoded; any other goes through zarr, the opens and reads going out together (figures:
        bench/README.md)."""
        parts = [(int(self.sample[k]), int(self.start[k]), int(self.num_points[k])) for k in ks]
        out: list[np.ndarray | None] = [None] * len(parts)
        chunks: dict[tuple[int, int], np.ndarray] = {}
        through_zarr = []
        for j, (i, start, n) in enumerate(parts):
            codec = self._direct_codec(i)
            if codec == "raw":
                out[j] = self._raw_rows(i, start, n)
                continue
            if codec != "zstd":
                through_zarr.append(j)
                continue
            first, last = start // ROWS_PER_CHUNK, (start + n - 1) // ROWS_PER_CHUNK
            for c in range(first, last + 1):
                if (i, c) not in chunks:
                    chunks[i, c] = self._chunk(i, c)
            rows = np.concatenate([chunks[i, c] for c in range(first, last + 1)]) if last > first else chunks[i, first]
            offset = start - first * ROWS_PER_CHUNK
            out[j] = rows[offset:offset + n].copy()

        async def read(i: int, start: int, n: int) -> np.ndarray:
            return await (await self._array(i)).getitem(slice(start, start + n))

        async def read_all():
            return await asyncio.gather(*(read(*parts[j]) for j in through_zarr))

        if through_zarr:
            for j, points in zip(through_zarr, sync(read_all()), strict=True):
                out[j] = points
        return out

    def object_points(self, k: int) -> np.ndarray:
        """(n, 5) float32 points of object k."""
        return self.points_of([k])[0]


def open_objects(root: zarr.Group, index: SampleIndex, samples: np.ndarray, store_path: Path,
                 rebuild: str) -> ObjectDatabase:
    """The database of a store's complete ``samples``; refuses one that is missing or empty.

    ``rebuild`` is the command that rebuilds it, for the message.
    """
    if COUNTS_ARRAY not in root or not root.attrs.get("objects", False):
        raise ObjectDatabaseError(f"{store_path} has no object database (it was preprocessed with --no-objects, "
                                  f"or is not a train split); rebuild it with: {rebuild}")
    counts = read_counts(root, store_path)
    lost = missing_samples(counts, store_path, samples)
    if len(lost):
        raise ObjectDatabaseError(f"{store_path}: the object points of {len(lost)} samples are missing (first: "
                                  f"objects/{lost[0]}); rerun the same command to rebuild them: {rebuild}")
    db = ObjectDatabase(root, index, samples, counts)
    if len(db) == 0:
        raise ObjectDatabaseError(f"{store_path}: the object database is empty over {len(samples)} samples; "
                                  f"rebuild it with: {rebuild}")
    return db
