"""Raycasting kernels: instantaneous visibility, temporal occupancy and Alg. 1 augmentation.

Every ray is traversed with Amanatides & Woo (1987) exactly as OctoMap's ``computeRayKeys``
does it (float32 inputs and direction, double-precision tMax/tDelta accumulated step by step,
ties between axes broken towards the later axis, the same two stopping rules), so the voxels a
ray crosses equal OctoMap's voxel for voxel. Per sweep, OctoMap's discretization applies
(``computeUpdate``): the sensor's own voxel is free, the end voxel is not marked free, a ray that
starts and ends in one voxel marks nothing free, and a voxel holding an endpoint is occupied
even if other rays cross it; each voxel is updated once per sweep.

Volumes are laid out (z, y, x) on a :class:`~wysiwyg.pipeline.config.Grid`. Points outside the
grid are cast too: their rays mark free the in-grid voxels they cross, nothing occupied.

Labels: ``OCCUPIED = 1``, ``UNKNOWN = 0``, ``FREE = -1``.

Alg. 1 (paper), with P the original points and Q the pasted ones, per sweep:

- every mode: a ray of P stops at the first voxel holding Q points (real points behind a pasted
  object are removed);
- ``naive``: rays of Q cross P's voxels without changing them (occupied wins);
- ``culling``: a ray of Q stops at the first voxel holding P points (occluded pasted points
  are removed);
- ``drilling``: rays of Q pass through P's voxels and set them free (real points in front of a
  pasted object are removed).

Two flaws of the released code are fixed: a ray of one pasted object stops at voxels holding
another pasted object's points (pasted objects occlude each other), and a voxel holding the
endpoint of a pasted ray that is reached stays occupied even if it also holds real points.
A point survives if its voxel ends occupied; a point outside the grid survives unless its ray
was stopped.

The kernels are pure numba functions (``nogil``, cached on disk); the wrappers check and convert
their inputs.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numba as nb
import numpy as np
from numba import types
from numba.extending import overload
from wysiwyg.pipeline.config import Grid, LogOddsConfig

# numba's pedantic SSA check misreports a variable of the inlined _visit overload; harmless
warnings.filterwarnings("ignore", category=nb.core.errors.NumbaIRAssumptionWarning)

OCCUPIED = np.int8(1)
UNKNOWN = np.int8(0)
FREE = np.int8(-1)

MODES = ("naive", "culling", "drilling")
_MODE_CODE = {"naive": 0, "culling": 1, "drilling": 2}
NO_VOXEL = -1
MAX_SWEEPS = 63  # per-sweep stamps 2s + 1 and 2s + 2 fit an int8

# error_model="numpy": IEEE division (a zero length gives inf / nan, as in OctoMap's C++), and no
# zero checks in the hot loop
JIT = {"cache": True, "nogil": True, "error_model": "numpy"}
ngjit = nb.njit(**JIT)
ngjit_parallel = nb.njit(**JIT, parallel=True)


@nb.njit(**JIT, inline="always")
def _key(coord, inv_res):
    """OctoMap's coordToKey without the tree offset: floor(coordinate / resolution)."""
    return int(math.floor(inv_res * np.float64(coord)))


@nb.njit(**JIT, inline="always")
def _end_voxel(px, py, pz, inv_res, lo, dims):
    """Linear index of the voxel holding a point, NO_VOXEL outside the grid."""
    gx = _key(px, inv_res) - lo[0]
    gy = _key(py, inv_res) - lo[1]
    gz = _key(pz, inv_res) - lo[2]
    if gx < 0 or gy < 0 or gz < 0 or gx >= dims[0] or gy >= dims[1] or gz >= dims[2]:
        return NO_VOXEL
    return (gz * dims[1] + gy) * dims[0] + gx


def _visit(idx, n, marks, occ_mark, free_mark, misses, buf):
    """One voxel a ray marks free: into buf, or onto marks (and misses) unless already marked.

    Specialised at compile time on which of marks / misses / buf are None (see the overload).
    """


@overload(_visit, inline="always", jit_options={"error_model": "numpy"})
def _visit_overload(idx, n, marks, occ_mark, free_mark, misses, buf):
    if isinstance(marks, types.NoneType):
        def into_buffer(idx, n, marks, occ_mark, free_mark, misses, buf):
            buf[n] = idx
        return into_buffer
    if isinstance(misses, types.NoneType):
        def mark(idx, n, marks, occ_mark, free_mark, misses, buf):
            s = marks[idx]
            # branch-free: whether a voxel is new is unpredictable
            new = (s != occ_mark) & (s != free_mark)
            marks[idx] = s + new * (free_mark - s)
        return mark

    def mark_and_count(idx, n, marks, occ_mark, free_mark, misses, buf):
        s = marks[idx]
        new = (s != occ_mark) & (s != free_mark)
        marks[idx] = s + new * (free_mark - s)
        misses[idx] += new
    return mark_and_count


@nb.njit(**JIT, inline="always")
def _walk(ox, oy, oz, px, py, pz, res, inv_res, lo, dims, marks, occ_mark, free_mark, misses, buf):
    """Walks one ray from the origin o to the point p over the voxels it marks free.

    All six coordinates are float32. The voxels are the in-grid ones among the origin's voxel and
    every voxel crossed before the end voxel (OctoMap's ``computeRayKeys``); none when o and p
    share a voxel. Each is passed to :func:`_visit` (buf, or marks and misses; the unused ones
    are None, which numba prunes at compile time). Returns the number of voxels visited.
    """
    sx, sy, sz = _key(ox, inv_res), _key(oy, inv_res), _key(oz, inv_res)
    ex, ey, ez = _key(px, inv_res), _key(py, inv_res), _key(pz, inv_res)
    if sx == ex and sy == ey and sz == ez:
        return 0
    # direction and length in float32, as octomath::Vector3
    dx = px - ox
    dy = py - oy
    dz = pz - oz
    length = np.float32(math.sqrt(np.float64(dx * dx + dy * dy + dz * dz)))
    dx = dx / length
    dy = dy / length
    dz = dz / length
    half = np.float64(np.float32(res * 0.5))
    big = 1.7976931348623157e308
    stx = 1 if dx > 0 else (-1 if dx < 0 else 0)
    sty = 1 if dy > 0 else (-1 if dy < 0 else 0)
    stz = 1 if dz > 0 else (-1 if dz < 0 else 0)
    if stx != 0:
        tx = ((sx + 0.5) * res + stx * half - np.float64(ox)) / np.float64(dx)
        ddx = res / abs(np.float64(dx))
    else:
        tx, ddx = big, big
    if sty != 0:
        ty = ((sy + 0.5) * res + sty * half - np.float64(oy)) / np.float64(dy)
        ddy = res / abs(np.float64(dy))
    else:
        ty, ddy = big, big
    if stz != 0:
        tz = ((sz + 0.5) * res + stz * half - np.float64(oz)) / np.float64(dz)
        ddz = res / abs(np.float64(dz))
    else:
        tz, ddz = big, big
    flen = np.float64(length)

    nx, ny, nz = dims[0], dims[1], dims[2]
    gx, gy, gz = sx - lo[0], sy - lo[1], sz - lo[2]
    egx, egy, egz = ex - lo[0], ey - lo[1], ez - lo[2]
    # axes on which the ray is outside the grid; leaving the grid (or never entering) ends the walk
    n_out = 0
    if gx < 0 or gx >= nx:
        if (gx < 0 and stx <= 0) or (gx >= nx and stx >= 0):
            return 0
        n_out += 1
    if gy < 0 or gy >= ny:
        if (gy < 0 and sty <= 0) or (gy >= ny and sty >= 0):
            return 0
        n_out += 1
    if gz < 0 or gz >= nz:
        if (gz < 0 and stz <= 0) or (gz >= nz and stz >= 0):
            return 0
        n_out += 1
    exit_x = nx if stx > 0 else -1  # the key at which the walk leaves the grid on each axis
    exit_y = ny if sty > 0 else -1
    exit_z = nz if stz > 0 else -1
    enter_x = 0 if stx > 0 else nx - 1  # and at which it enters it, from outside
    enter_y = 0 if sty > 0 else ny - 1
    enter_z = 0 if stz > 0 else nz - 1
    idx = (gz * ny + gy) * nx + gx
    sdx, sdy, sdz = stx, sty * nx, stz * nx * ny
    n = 0
    if n_out == 0:
        _visit(idx, n, marks, occ_mark, free_mark, misses, buf)
        n = 1
    remaining = abs(ex - sx) + abs(ey - sy) + abs(ez - sz)
    while True:
        # OctoMap's choice of axis: the smallest tMax, ties going to the later axis
        if tx < ty and tx < tz:
            tx += ddx
            gx += stx
            idx += sdx
            if gx == exit_x:
                break
            if gx == enter_x:
                n_out -= 1
        elif not tx < ty and ty < tz:
            ty += ddy
            gy += sty
            idx += sdy
            if gy == exit_y:
                break
            if gy == enter_y:
                n_out -= 1
        else:
            tz += ddz
            gz += stz
            idx += sdz
            if gz == exit_z:
                break
            if gz == enter_z:
                n_out -= 1
        remaining -= 1
        # the two stopping rules can only fire within a voxel or two of the end (remaining counts
        # the steps to the end voxel until the walk overshoots it, then goes negative)
        if remaining <= 3:
            if remaining == 0 and gx == egx and gy == egy and gz == egz:
                break  # reached the end voxel
            if min(tx, min(ty, tz)) > flen:
                break  # passed the endpoint without entering its voxel (rounding)
        if n_out == 0:
            _visit(idx, n, marks, occ_mark, free_mark, misses, buf)
            n += 1
    return n


@nb.njit(**JIT, inline="always")
def _trace(ox, oy, oz, px, py, pz, res, inv_res, lo, dims, buf):
    """The voxels a ray marks free, in order from the sensor, written to buf; returns their count."""
    return _walk(ox, oy, oz, px, py, pz, res, inv_res, lo, dims, None, 0, 0, None, buf)


@ngjit
def trace_ray(origin, point, res, lo, dims):
    """The in-grid voxels one ray marks free (linear indices, in order). For tests and tools."""
    buf = np.empty(dims[0] + dims[1] + dims[2] + 3, dtype=np.int64)
    n = _trace(origin[0], origin[1], origin[2], point[0], point[1], point[2], res, 1.0 / res, lo, dims, buf)
    return buf[:n].copy()


@ngjit
def _count_steps(points, origin, res, lo, dims):
    buf = np.empty(dims[0] + dims[1] + dims[2] + 3, dtype=np.int64)
    total = 0
    for i in range(points.shape[0]):
        total += _trace(origin[0], origin[1], origin[2], points[i, 0], points[i, 1], points[i, 2],
                        res, 1.0 / res, lo, dims, buf)
    return total


def voxel_steps(points: np.ndarray, origin: np.ndarray, grid: Grid) -> int:
    """How many in-grid voxels the rays of one sweep walk through (for benchmarks)."""
    return int(_count_steps(_as_points(points, "points"), _as_origin(origin), *_grid_args(grid)))


def _chunks(n: int, n_chunks: int) -> np.ndarray:
    return np.linspace(0, n, n_chunks + 1).astype(np.int64)


@ngjit_parallel
def _instantaneous_kernel(points, origin, res, lo, dims, bounds, out):
    inv_res = 1.0 / res
    n = points.shape[0]
    for i in nb.prange(n):
        v = _end_voxel(points[i, 0], points[i, 1], points[i, 2], inv_res, lo, dims)
        if v != NO_VOXEL:
            out[v] = 1
    # free marks only ever turn UNKNOWN into FREE, so the threads' writes commute
    for c in nb.prange(bounds.shape[0] - 1):
        for i in range(bounds[c], bounds[c + 1]):
            _walk(origin[0], origin[1], origin[2], points[i, 0], points[i, 1], points[i, 2],
                  res, inv_res, lo, dims, out, np.int8(1), np.int8(-1), None, None)


@ngjit
def _sweep_counts(points, origin, res, lo, dims, stamp, occ_mark, free_mark, hits, misses):
    """Adds one sweep's hits and misses; stamp (V,) int8 remembers what this sweep did per voxel."""
    inv_res = 1.0 / res
    n = points.shape[0]
    for i in range(n):
        v = _end_voxel(points[i, 0], points[i, 1], points[i, 2], inv_res, lo, dims)
        if v != NO_VOXEL and stamp[v] != occ_mark:
            stamp[v] = occ_mark
            hits[v] += 1
    for i in range(n):
        _walk(origin[0], origin[1], origin[2], points[i, 0], points[i, 1], points[i, 2],
              res, inv_res, lo, dims, stamp, occ_mark, free_mark, misses, None)


@ngjit_parallel
def _temporal_counts_kernel(points, offsets, origins, res, lo, dims, hits, misses):
    """Sweeps are split among the chunks (rows of hits/misses), each with its own stamp array."""
    n_chunks = hits.shape[0]
    n_sweeps = offsets.shape[0] - 1
    n_vox = hits.shape[1]
    for c in nb.prange(n_chunks):
        stamp = np.zeros(n_vox, dtype=np.int8)  # 2s + 1: occupied in sweep s, 2s + 2: free
        for s in range(c, n_sweeps, n_chunks):
            _sweep_counts(points[offsets[s]:offsets[s + 1]], origins[s], res, lo, dims, stamp,
                          np.int8(2 * s + 1), np.int8(2 * s + 2), hits[c], misses[c])
    if n_chunks > 1:  # fold the chunks into the first, in parallel over voxel ranges
        step = 1 << 16
        for b in nb.prange((n_vox + step - 1) // step):
            for c in range(1, n_chunks):
                for v in range(b * step, min(n_vox, (b + 1) * step)):
                    hits[0, v] += hits[c, v]
                    misses[0, v] += misses[c, v]


@ngjit
def _temporal_clamped_kernel(points, offsets, origins, res, lo, dims, hit, miss, lo_clamp, hi_clamp,
                             logodds, known):
    """OctoMap's update, oldest sweep first: float32 sums clamped after every update."""
    n_vox = logodds.shape[0]
    stamp = np.zeros(n_vox, dtype=np.int8)
    buf = np.empty(dims[0] + dims[1] + dims[2] + 3, dtype=np.int64)
    inv_res = 1.0 / res
    for s in range(offsets.shape[0] - 1):
        occ_mark, free_mark = np.int8(2 * s + 1), np.int8(2 * s + 2)
        pts = points[offsets[s]:offsets[s + 1]]
        o = origins[s]
        for i in range(pts.shape[0]):
            v = _end_voxel(pts[i, 0], pts[i, 1], pts[i, 2], inv_res, lo, dims)
            if v != NO_VOXEL and stamp[v] != occ_mark:
                stamp[v] = occ_mark
                known[v] = True
                value = logodds[v] + hit
                logodds[v] = min(max(value, lo_clamp), hi_clamp)
        for i in range(pts.shape[0]):
            m = _trace(o[0], o[1], o[2], pts[i, 0], pts[i, 1], pts[i, 2], res, inv_res, lo, dims, buf)
            for j in range(m):
                v = buf[j]
                st = stamp[v]
                if st != occ_mark and st != free_mark:
                    stamp[v] = free_mark
                    known[v] = True
                    value = logodds[v] + miss
                    logodds[v] = min(max(value, lo_clamp), hi_clamp)


# flags of the augmentation kernel
_OCC_P, _OCC_Q, _FREE, _DRILLED = 1, 2, 4, 8


@ngjit
def _augmented_kernel(points, pasted, pasted_object, origin, res, lo, dims, mode, labels, keep_p, keep_q):
    inv_res = 1.0 / res
    n_vox = labels.shape[0]
    blocker_q = np.zeros(n_vox, dtype=np.int32)  # 0: none, k + 1: object k, -1: several objects
    holds_p = np.zeros(n_vox, dtype=np.bool_)
    flags = np.zeros(n_vox, dtype=np.uint8)
    end_p = np.empty(points.shape[0], dtype=np.int64)
    end_q = np.empty(pasted.shape[0], dtype=np.int64)
    buf = np.empty(dims[0] + dims[1] + dims[2] + 3, dtype=np.int64)
    for i in range(pasted.shape[0]):
        v = _end_voxel(pasted[i, 0], pasted[i, 1], pasted[i, 2], inv_res, lo, dims)
        end_q[i] = v
        if v != NO_VOXEL:
            k = pasted_object[i] + 1
            if blocker_q[v] == 0:
                blocker_q[v] = k
            elif blocker_q[v] != k:
                blocker_q[v] = -1
    for i in range(points.shape[0]):
        v = _end_voxel(points[i, 0], points[i, 1], points[i, 2], inv_res, lo, dims)
        end_p[i] = v
        if v != NO_VOXEL:
            holds_p[v] = True
    # rays of P, stopped by pasted points
    for i in range(points.shape[0]):
        m = _trace(origin[0], origin[1], origin[2], points[i, 0], points[i, 1], points[i, 2],
                   res, inv_res, lo, dims, buf)
        stopped = False
        for j in range(m):
            v = buf[j]
            if blocker_q[v] != 0:
                stopped = True
                break
            flags[v] |= _FREE
        v = end_p[i]
        if not stopped and v != NO_VOXEL:
            if blocker_q[v] != 0:
                stopped = True  # the voxel is the pasted object's; it decides
            else:
                flags[v] |= _OCC_P
        keep_p[i] = not stopped  # final for points outside the grid
    # rays of Q: stopped by other pasted objects; P's voxels per mode
    for i in range(pasted.shape[0]):
        k = pasted_object[i] + 1
        m = _trace(origin[0], origin[1], origin[2], pasted[i, 0], pasted[i, 1], pasted[i, 2],
                   res, inv_res, lo, dims, buf)
        stopped = False
        for j in range(m):
            v = buf[j]
            b = blocker_q[v]
            if b != 0 and b != k:
                stopped = True
                break
            if holds_p[v] and b == 0:
                if mode == 1:  # culling
                    stopped = True
                    break
                if mode == 2:  # drilling
                    flags[v] |= _DRILLED
            flags[v] |= _FREE
        v = end_q[i]
        if not stopped and v != NO_VOXEL:
            flags[v] |= _OCC_Q
        keep_q[i] = not stopped
    for v in range(n_vox):
        f = flags[v]
        if (f & _OCC_Q) or ((f & _OCC_P) and not (f & _DRILLED)):
            labels[v] = 1
        elif f & (_FREE | _DRILLED):
            labels[v] = -1
    for i in range(points.shape[0]):
        if end_p[i] != NO_VOXEL:
            keep_p[i] = labels[end_p[i]] == 1
    for i in range(pasted.shape[0]):
        if end_q[i] != NO_VOXEL:
            keep_q[i] = labels[end_q[i]] == 1


def _as_points(points: np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{what} must be an (N, >=3) array, got shape {arr.shape}")
    xyz = np.ascontiguousarray(arr[:, :3], dtype=np.float32)
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise ValueError(f"{what} holds {int(bad.sum())} non-finite points; drop them before casting")
    return xyz


def _as_origin(origin: np.ndarray) -> np.ndarray:
    o = np.asarray(origin, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or not np.isfinite(o).all():
        raise ValueError(f"a sensor origin must be 3 finite numbers, got {origin!r}")
    return o.astype(np.float32)


def _grid_args(grid: Grid) -> tuple[float, np.ndarray, np.ndarray]:
    return float(grid.voxel), grid.lower_key, grid.dims_xyz


def instantaneous_visibility(points: np.ndarray, origin: np.ndarray, grid: Grid,
                             threads: int | None = None) -> np.ndarray:
    """Visibility of one sweep: int8 (nz, ny, nx), occupied 1 / unknown 0 / free -1.

    points (N, >=3) in metres in the grid's frame (only x, y, z are used); origin (3,) the
    sensor position in the same frame. ``threads`` splits the rays (default: numba's count).
    """
    pts, o = _as_points(points, "points"), _as_origin(origin)
    res, lo, dims = _grid_args(grid)
    out = np.zeros(int(np.prod(grid.shape)), dtype=np.int8)
    n_chunks = max(1, (threads or nb.get_num_threads()) * 4)
    _instantaneous_kernel(pts, o, res, lo, dims, _chunks(len(pts), n_chunks), out)
    return out.reshape(grid.shape)


@dataclass(frozen=True)
class TemporalCounts:
    """Per voxel, in how many sweeps it was occupied (hits) and free (misses); uint8 (nz, ny, nx)."""

    hits: np.ndarray
    misses: np.ndarray

    def logodds(self, cfg: LogOddsConfig) -> np.ndarray:
        """Unclamped summed log-odds, float32 (the released code's rule)."""
        return (self.hits.astype(np.float32) * np.float32(cfg.hit)
                + self.misses.astype(np.float32) * np.float32(cfg.miss))

    @property
    def known(self) -> np.ndarray:
        return (self.hits > 0) | (self.misses > 0)


def _stack_sweeps(sweeps: Sequence[np.ndarray], origins: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if len(sweeps) == 0:
        raise ValueError("temporal occupancy needs at least one sweep")
    if len(sweeps) > MAX_SWEEPS:
        raise ValueError(f"at most {MAX_SWEEPS} sweeps per sample (int8 stamps), got {len(sweeps)}")
    orig = np.asarray(origins, dtype=np.float64)
    if orig.shape != (len(sweeps), 3) or not np.isfinite(orig).all():
        raise ValueError(f"origins must be ({len(sweeps)}, 3) finite, got shape {orig.shape}")
    pts = [_as_points(s, f"sweep {i}") for i, s in enumerate(sweeps)]
    offsets = np.zeros(len(pts) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(p) for p in pts])
    stacked = np.concatenate(pts) if offsets[-1] else np.zeros((0, 3), np.float32)
    return stacked, offsets, np.ascontiguousarray(orig.astype(np.float32))


def temporal_counts(sweeps: Sequence[np.ndarray], origins: np.ndarray, grid: Grid,
                    threads: int | None = None) -> TemporalCounts:
    """Hit and miss counts over sweeps, each cast from its own origin (all in the grid's frame).

    The unclamped log-odds are a function of the counts, so they are exact and independent of
    the sweeps' order. With more than one thread, the sweeps are shared among the threads.
    """
    pts, offsets, orig = _stack_sweeps(sweeps, origins)
    res, lo, dims = _grid_args(grid)
    n_chunks = max(1, min(threads or nb.get_num_threads(), len(sweeps)))
    n_vox = int(np.prod(grid.shape))
    hits = np.zeros((n_chunks, n_vox), dtype=np.uint8)
    misses = np.zeros((n_chunks, n_vox), dtype=np.uint8)
    _temporal_counts_kernel(pts, offsets, orig, res, lo, dims, hits, misses)
    return TemporalCounts(hits[0].reshape(grid.shape), misses[0].reshape(grid.shape))


def temporal_logodds(sweeps: Sequence[np.ndarray], origins: np.ndarray, grid: Grid,
                     cfg: LogOddsConfig, threads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Summed log-odds (float32 (nz, ny, nx)) and the known mask, oldest sweep first.

    ``cfg.clamp`` false: the released code's unclamped sum (from :func:`temporal_counts`).
    True: OctoMap's rule, float32 sums clamped to [clamp_min, clamp_max] after every update.
    """
    if not cfg.clamp:
        counts = temporal_counts(sweeps, origins, grid, threads)
        return counts.logodds(cfg), counts.known
    pts, offsets, orig = _stack_sweeps(sweeps, origins)
    res, lo, dims = _grid_args(grid)
    n_vox = int(np.prod(grid.shape))
    logodds = np.zeros(n_vox, dtype=np.float32)
    known = np.zeros(n_vox, dtype=np.bool_)
    _temporal_clamped_kernel(pts, offsets, orig, res, lo, dims, np.float32(cfg.hit), np.float32(cfg.miss),
                             np.float32(cfg.clamp_min), np.float32(cfg.clamp_max), logodds, known)
    return logodds.reshape(grid.shape), known.reshape(grid.shape)


@dataclass(frozen=True)
class AugmentedSweep:
    """Alg. 1 on one sweep: the volume and which original and pasted points survive."""

    labels: np.ndarray  # int8 (nz, ny, nx)
    keep_points: np.ndarray  # bool (N,)
    keep_pasted: np.ndarray  # bool (M,)


def augmented_visibility(points: np.ndarray, pasted: np.ndarray, pasted_object: np.ndarray,
                         origin: np.ndarray, grid: Grid, mode: str = "drilling") -> AugmentedSweep:
    """Paper Alg. 1 (with the two fixes in the module docstring) for one sweep.

    points (N, >=3) the original sweep, pasted (M, >=3) the pasted objects' points and
    pasted_object (M,) which object each belongs to, all in the grid's frame; origin (3,).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    p, q, o = _as_points(points, "points"), _as_points(pasted, "pasted points"), _as_origin(origin)
    obj = np.ascontiguousarray(pasted_object, dtype=np.int64).reshape(-1)
    if obj.shape[0] != q.shape[0]:
        raise ValueError(f"pasted_object has {obj.shape[0]} entries for {q.shape[0]} pasted points")
    res, lo, dims = _grid_args(grid)
    labels = np.zeros(int(np.prod(grid.shape)), dtype=np.int8)
    keep_p = np.zeros(p.shape[0], dtype=np.bool_)
    keep_q = np.zeros(q.shape[0], dtype=np.bool_)
    _augmented_kernel(p, q, obj, o, res, lo, dims, _MODE_CODE[mode], labels, keep_p, keep_q)
    return AugmentedSweep(labels.reshape(grid.shape), keep_p, keep_q)
