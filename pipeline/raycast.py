"""Raycasting kernels: instantaneous visibility, temporal occupancy and Alg. 1 augmentation.

Every ray is walked by :mod:`wysiwyg.pipeline.traversal` (Amanatides & Woo exactly as OctoMap's
``computeRayKeys``), so the voxels a ray crosses equal OctoMap's voxel for voxel. Per sweep,
OctoMap's discretization applies (``computeUpdate``): the sensor's own voxel is free, the end
voxel is not marked free, a ray that starts and ends in one voxel marks nothing free, and a voxel
holding an endpoint is occupied even if other rays cross it; each voxel is updated once per sweep.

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

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numba as nb
import numpy as np
from wysiwyg.pipeline.config import Grid, LogOddsConfig
from wysiwyg.pipeline.jit import JIT, ngjit, ngjit_parallel
from wysiwyg.pipeline.traversal import (
    BOX_MARGIN,
    CULLING,
    DRILLING,
    FREE,
    MODES,
    NO_BLOCKER,
    NO_VOXEL,
    OCCUPIED,
    UNKNOWN,
    Mode,
    as_origin,
    as_points,
    end_voxel,
    grid_args,
    kernel_grid,
    key,
    mark_blocker,
    object_boxes,
    popcount,
    ray_buffer,
    rays_meet_boxes,
    trace,
    walk_marking,
    walk_until_blocked,
)

__all__ = ["FREE", "MODES", "OCCUPIED", "UNKNOWN", "Mode", "AugmentScratch", "AugmentedCounts", "AugmentedSweep",
           "TemporalCounts", "augmented_codes", "augmented_counts", "augmented_visibility", "codes_hold",
           "instantaneous_visibility", "temporal_codes", "temporal_counts", "temporal_logodds", "trace_ray",
           "voxel_steps"]

MAX_SWEEPS = 63  # per-sweep stamps 2s + 1 and 2s + 2 fit an int8


@ngjit
def trace_ray(origin, point, res, lo, dims):
    """The in-grid voxels one ray marks free (linear indices, in order). For tests and tools."""
    buf = ray_buffer(dims)
    n = trace(origin[0], origin[1], origin[2], point[0], point[1], point[2], res, 1.0 / res, lo, dims, buf)
    return buf[:n].copy()


@ngjit
def _count_steps(points, origin, res, lo, dims):
    buf = ray_buffer(dims)
    total = 0
    for i in range(points.shape[0]):
        total += trace(origin[0], origin[1], origin[2], points[i, 0], points[i, 1], points[i, 2],
                        res, 1.0 / res, lo, dims, buf)
    return total


def voxel_steps(points: np.ndarray, origin: np.ndarray, grid: Grid) -> int:
    """How many in-grid voxels the rays of one sweep walk through (for benchmarks)."""
    return int(_count_steps(as_points(points, "points"), as_origin(origin), *grid_args(grid)))


@ngjit
def _halves_by_y(points, oy, out):
    """points' x y z copied into out (N, 3) split by the side of the sensor's y they lie on, each
    side in the points' order: out[:a] the points at y >= oy, out[a:] the others; returns a.
    Without a branch, so that the points' order (nuScenes': by azimuth; KITTI's: by laser) costs
    the same. A copy, not an index (one compile of the kernel then serves one thread and several).
    The order kept: nuScenes' two threads then walk their halves in one sense of rotation, half a
    turn apart, where the second half reversed would bring them to the same azimuths at once
    (figures: bench/README.md)."""
    n = points.shape[0]
    a = 0
    for i in range(n):
        a += np.int64(points[i, 1] >= oy)
    up, down = 0, a
    for i in range(n):
        is_up = np.int64(points[i, 1] >= oy)
        k = up * is_up + down * (1 - is_up)
        out[k, 0], out[k, 1], out[k, 2] = points[i, 0], points[i, 1], points[i, 2]
        up += is_up
        down += 1 - is_up
    return a


@ngjit
def _thread_shares(n_threads, n_rays, n_up, oy, res, lo, dims):
    """Per thread, its rays [start, stop) and its rows [y0, y1) of the grid: the first threads share
    the rays to y >= the sensor's oy (the first n_up) and the rows from the sensor's row up, the
    others the rest (one thread: all of both). Rays to one side of the sensor's y cross only rows on
    that side (and its own row), so each thread clears and writes rows the other threads touch at
    most there."""
    ny = dims[1]
    row = min(max(key(oy, 1.0 / res) - lo[1], 0), ny)  # the sensor's row, clamped to the grid
    shares = np.zeros((n_threads, 4), np.int64)
    if n_threads == 1:
        shares[0, 1], shares[0, 3] = n_rays, ny
        return shares
    up = min(max((n_threads * n_up + n_rays // 2) // max(n_rays, 1), 1), n_threads - 1)  # threads for y >= oy
    for t in range(n_threads):
        if t < up:
            shares[t, 0], shares[t, 1] = n_up * t // up, n_up * (t + 1) // up
            shares[t, 2], shares[t, 3] = row + (ny - row) * t // up, row + (ny - row) * (t + 1) // up
        else:
            k, m = t - up, n_threads - up
            shares[t, 0] = n_up + (n_rays - n_up) * k // m
            shares[t, 1] = n_up + (n_rays - n_up) * (k + 1) // m
            shares[t, 2], shares[t, 3] = row * k // m, row * (k + 1) // m
    return shares


@ngjit_parallel
def _instantaneous_kernel(points, origin, grid, shares, out):
    """The volume of one sweep into out (any contents on entry), a thread per row of shares (see
    _thread_shares): each clears its rows (calloc would clear on the calling thread alone), walks
    its rays and marks their endpoints. The rays first: a free mark is a plain write (FREE |
    anything is FREE), so the threads' writes commute, and with more than one thread the two voxels
    every ray starts in are marked once a thread (walk_marking's near_once); then the endpoints' voxels,
    occupied whatever crossed them. With the rays and rows split by the side of the sensor's y
    (:func:`_halves_by_y`), two threads scale as well whatever the points' order, shuffled
    included (figures: bench/README.md)."""
    inv_res, lo, dims = grid.inv_res, grid.lo, grid.dims
    free = np.int8(FREE)
    nx, ny = dims[0], dims[1]
    n_threads = shares.shape[0]
    for t in nb.prange(n_threads):
        for z in range(dims[2]):
            out[(z * ny + shares[t, 2]) * nx:(z * ny + shares[t, 3]) * nx] = UNKNOWN
    for t in nb.prange(n_threads):
        walk_marking(origin, points, None, shares[t, 0], shares[t, 1], grid, out, free, near_once=n_threads > 1)
    for t in nb.prange(n_threads):
        for i in range(shares[t, 0], shares[t, 1]):
            v = end_voxel(points[i, 0], points[i, 1], points[i, 2], inv_res, lo, dims)
            if v != NO_VOXEL:
                out[v] = OCCUPIED


@ngjit
def _sweep_bits(points, origin, grid, bit, free, occ):
    """Sets one sweep's bit in occ on the voxels holding its points and in free on the voxels its
    rays cross (OctoMap's update of the sweep: occupied where occ has the bit, else free where free
    has it)."""
    for i in range(points.shape[0]):
        v = end_voxel(points[i, 0], points[i, 1], points[i, 2], grid.inv_res, grid.lo, grid.dims)
        if v != NO_VOXEL:
            occ[v] |= bit
    walk_marking(origin, points, None, 0, points.shape[0], grid, free, bit)


@nb.njit(**JIT, inline="always")
def _labels_code(free, occ, hit_step, miss_step):
    """A voxel's code of its words of label bits, a bit a sweep: hit_step a bit of occ (occupied),
    miss_step a bit of free that occ lacks (free)."""
    return np.uint8(popcount(occ) * hit_step + popcount(free & ~occ) * miss_step)


@ngjit
def _flush_codes_added(free, occ, codes, hit_step, miss_step):
    """codes += the code of each voxel's words of free and occ (as :func:`_flush_codes` makes
    it); both are zeroed (a loop LLVM vectorises)."""
    for v in range(free.shape[0]):
        codes[v] += _labels_code(free[v], occ[v], hit_step, miss_step)
        free[v] = 0
        occ[v] = 0


@ngjit_parallel
def _sweeps_into_planes(points, offsets, origins, grid, free, occ):
    """Sweep s goes to chunk s % C, as bit s // C of that chunk's rows of free and occ (zero on
    entry; at most as many sweeps a chunk as their words have bits)."""
    n_chunks = free.shape[0]
    n_sweeps = offsets.shape[0] - 1
    for c in nb.prange(n_chunks):
        for s in range(c, n_sweeps, n_chunks):
            _sweep_bits(points[offsets[s]:offsets[s + 1]], origins[s], grid, free.dtype.type(1 << (s // n_chunks)),
                        free[c], occ[c])


_FLUSH_STEP = 1 << 16  # the planes are flushed in parallel over voxel ranges of this size


@ngjit_parallel
def _planes_into_counts(free, occ, hits, misses):
    """Each voxel's hits and misses over the planes' sweeps added to hits and misses; the planes
    zeroed again for the next call."""
    n_chunks, n_vox = free.shape
    for b in nb.prange((n_vox + _FLUSH_STEP - 1) // _FLUSH_STEP):
        start, stop = b * _FLUSH_STEP, min(n_vox, (b + 1) * _FLUSH_STEP)
        for c in range(n_chunks):
            _flush_planes(free[c, start:stop], occ[c, start:stop], hits[start:stop], misses[start:stop])


@ngjit_parallel
def _planes_into_codes(free, occ, codes, hit_step, miss_step):
    """As :func:`_planes_into_counts`, into codes as hits * hit_step + misses * miss_step."""
    n_chunks, n_vox = free.shape
    for b in nb.prange((n_vox + _FLUSH_STEP - 1) // _FLUSH_STEP):
        start, stop = b * _FLUSH_STEP, min(n_vox, (b + 1) * _FLUSH_STEP)
        for c in range(n_chunks):
            _flush_codes_added(free[c, start:stop], occ[c, start:stop], codes[start:stop], hit_step, miss_step)


@ngjit
def _temporal_clamped_kernel(points, offsets, origins, res, lo, dims, hit, miss, lo_clamp, hi_clamp,
                             logodds, known):
    """OctoMap's update, oldest sweep first: float32 sums clamped after every update."""
    n_vox = logodds.shape[0]
    stamp = np.zeros(n_vox, dtype=np.int8)
    buf = ray_buffer(dims)
    inv_res = 1.0 / res
    for s in range(offsets.shape[0] - 1):
        occ_mark, free_mark = np.int8(2 * s + 1), np.int8(2 * s + 2)
        pts = points[offsets[s]:offsets[s + 1]]
        o = origins[s]
        for i in range(pts.shape[0]):
            v = end_voxel(pts[i, 0], pts[i, 1], pts[i, 2], inv_res, lo, dims)
            if v != NO_VOXEL and stamp[v] != occ_mark:
                stamp[v] = occ_mark
                known[v] = True
                value = logodds[v] + hit
                logodds[v] = min(max(value, lo_clamp), hi_clamp)
        for i in range(pts.shape[0]):
            m = trace(o[0], o[1], o[2], pts[i, 0], pts[i, 1], pts[i, 2], res, inv_res, lo, dims, buf)
            for j in range(m):
                v = buf[j]
                st = stamp[v]
                if st != occ_mark and st != free_mark:
                    stamp[v] = free_mark
                    known[v] = True
                    value = logodds[v] + miss
                    logodds[v] = min(max(value, lo_clamp), hi_clamp)


PLANE_SWEEPS = 16  # the sweeps a word of the full recompute's label planes holds (uint16)


@ngjit
def _flush_planes(plane, occ, hits, misses):
    """hits += the set bits of each voxel's word of the occupied plane, misses += those of the free
    plane that the occupied one lacks; both are zeroed (a loop LLVM vectorises)."""
    for v in range(plane.shape[0]):
        o = occ[v]
        hits[v] += popcount(o)
        misses[v] += popcount(plane[v] & ~o)
        plane[v] = 0
        occ[v] = 0


@ngjit
def _flush_codes(plane, occ, codes, hit_step, miss_step):
    """codes = hits * hit_step + misses * miss_step of the planes' bits (as :func:`_flush_planes`
    counts them), written over codes' contents; both planes are zeroed."""
    for v in range(plane.shape[0]):
        codes[v] = _labels_code(plane[v], occ[v], hit_step, miss_step)
        plane[v] = 0
        occ[v] = 0


class AugmentInputs(NamedTuple):
    """A sample's sweeps as the full recompute takes them, stacked sweep after sweep."""

    points: np.ndarray  # (N, 3) float32: every sweep's real points
    p_off: np.ndarray  # (S + 1,) int64: sweep s's points are p_off[s]:p_off[s + 1]
    skip: np.ndarray  # (N,) bool: removed before Alg. 1 (naive mode's points inside a pasted box)
    pasted: np.ndarray  # (M, 3) float32: every sweep's pasted points
    q_off: np.ndarray  # (S + 1,) int64, as p_off
    pasted_object: np.ndarray  # (M,) int64: each pasted point's object
    origins: np.ndarray  # (S, 3) float32


class FullScratch(NamedTuple):
    """The full recompute's working arrays (kept by :class:`AugmentScratch`): per voxel, then a
    sweep's lists, any contents on entry unless said."""

    blocker_q: np.ndarray  # int16: the pasted endpoints' objects (traversal.mark_blocker); zero
    p_stamp: np.ndarray  # uint16: culling, a real endpoint of the stamped sweep lies here
    drilled: np.ndarray  # bool: a pasted ray crossed this real endpoint's voxel; all false
    drilled_list: np.ndarray  # int32: the drilled voxels of a sweep
    plane: np.ndarray  # uint16: a bit a sweep, a ray crossed the voxel; zero
    occ: np.ndarray  # uint16: a bit a sweep, a kept endpoint lies here; zero
    end_p: np.ndarray  # int64 (>= a sweep's points): the real points' voxels
    plain: np.ndarray  # int64: the rays that cannot meet a pasted voxel
    meeting: np.ndarray  # int64: those that can
    stopped: np.ndarray  # int64: the rays of P that a pasted voxel stopped
    meets: np.ndarray  # bool: whether a ray's segment meets a pasted object's box
    blocked: np.ndarray  # bool: a meeting ray stopped by a pasted voxel
    end_q: np.ndarray  # int64 (>= a sweep's pasted points): the pasted points' voxels
    q_rays: np.ndarray  # int64: the rays of Q, object by object
    own: np.ndarray  # int64: the voxels an object's walk clears from blocker_q
    q_blocked: np.ndarray  # bool: a ray of Q stopped at another object's voxel


@nb.njit(**JIT, inline="always")
def _block_pasted_endpoints(data, s, grid, blocker_q, end_q):
    """The voxel of each pasted point of sweep s into end_q (from the sweep's first point on), and
    into blocker_q as its object's: pasted endpoints block the other objects' rays."""
    q0 = data.q_off[s]
    for i in range(q0, data.q_off[s + 1]):
        v = end_voxel(data.pasted[i, 0], data.pasted[i, 1], data.pasted[i, 2], grid.inv_res, grid.lo, grid.dims)
        end_q[i - q0] = v
        if v != NO_VOXEL:
            mark_blocker(blocker_q, v, data.pasted_object[i])


@nb.njit(**JIT, inline="always")
def _pasted_rays_by_object(data, s, n_obj, scratch):
    """The rays of Q of sweep s listed object by object in q_rays (a counting sort), none blocked
    yet; returns where each object's rays start (n_obj + 1)."""
    q0, q1 = data.q_off[s], data.q_off[s + 1]
    q_start = np.zeros(n_obj + 1, np.int64)
    for i in range(q0, q1):
        q_start[data.pasted_object[i] + 1] += 1
    for j in range(n_obj):
        q_start[j + 1] += q_start[j]
    q_fill = q_start[:n_obj].copy()
    for i in range(q0, q1):
        scratch.q_rays[q_fill[data.pasted_object[i]]] = i
        q_fill[data.pasted_object[i]] += 1
    scratch.q_blocked[:q1 - q0] = False
    return q_start


@nb.njit(**JIT, inline="always")
def _lift_own_blockers(data, s, j, q_start, scratch):
    """Object j's own pasted voxels taken out of blocker_q (into own) for its rays' walk, which only
    another object's voxels (or a voxel of several objects') stop; returns their count."""
    q0 = data.q_off[s]
    n_own = 0
    for t in range(q_start[j], q_start[j + 1]):
        v = scratch.end_q[scratch.q_rays[t] - q0]
        if v != NO_VOXEL and scratch.blocker_q[v] == j + 1:
            scratch.blocker_q[v] = NO_BLOCKER
            scratch.own[n_own] = v
            n_own += 1
    return n_own


@nb.njit(**JIT, inline="always")
def _keep_reached_pasted(data, s, bit, scratch, keep_q):
    """After the pasted rays' walks: a ray of Q is kept unless blocked, and a kept ray's endpoint is
    occupied."""
    q0 = data.q_off[s]
    for t in range(data.q_off[s + 1] - q0):
        i = scratch.q_rays[t]
        keep_q[i] = not scratch.q_blocked[t]
        v = scratch.end_q[i - q0]
        if keep_q[i] and v != NO_VOXEL:
            scratch.occ[v] |= bit


@nb.njit(**JIT, inline="always")
def _sort_real_rays(data, s, grid, mode, mark, bit, any_box, scratch, keep_p):
    """Sweep s's real endpoints: their voxels into end_p, the removed ones not kept; with culling
    their voxels stamped mark (the pasted rays stop there); with drilling a point whose voxel a
    pasted ray crossed (and no pasted endpoint holds) is drilled: not kept, listed. The rays that
    may meet a pasted voxel are listed in meeting, the others in plain, whose endpoints are
    occupied. Returns (n_plain, n_meet, n_drilled)."""
    p0 = data.p_off[s]
    n_plain = n_meet = n_drilled = 0
    for i in range(p0, data.p_off[s + 1]):
        v = end_voxel(data.points[i, 0], data.points[i, 1], data.points[i, 2], grid.inv_res, grid.lo, grid.dims)
        scratch.end_p[i - p0] = v
        keep_p[i] = not data.skip[i]
        if data.skip[i]:
            continue
        if v != NO_VOXEL:
            u = np.uint64(v)
            if mode == CULLING:
                scratch.p_stamp[u] = mark
            if mode == DRILLING and scratch.plane[u] & bit and scratch.blocker_q[u] == NO_BLOCKER:
                keep_p[i] = False  # a pasted ray crossed its voxel: drilled, free
                if not scratch.drilled[u]:
                    scratch.drilled[u] = True
                    scratch.drilled_list[n_drilled] = u
                    n_drilled += 1
        if any_box and scratch.meets[i - p0]:
            scratch.meeting[n_meet] = i
            n_meet += 1
            continue
        scratch.plain[n_plain] = i
        n_plain += 1
        if v != NO_VOXEL:
            scratch.occ[v] |= bit
    return n_plain, n_meet, n_drilled


@nb.njit(**JIT, inline="always")
def _stopped_meeting_rays(data, s, n_meet, bit, scratch, keep_p):
    """After the meeting rays' walk: a ray stopped by a pasted voxel, or ending in one, is not kept
    (listed in stopped, for the end of the sweep); the others' endpoints are occupied. Returns
    the count stopped."""
    p0 = data.p_off[s]
    n_stopped = 0
    for t in range(n_meet):
        i = scratch.meeting[t]
        v = scratch.end_p[i - p0]
        if scratch.blocked[t] or (v != NO_VOXEL and scratch.blocker_q[v] != NO_BLOCKER):
            keep_p[i] = False
            scratch.stopped[n_stopped] = i
            n_stopped += 1
        elif v != NO_VOXEL:
            scratch.occ[v] |= bit
    return n_stopped


@nb.njit(**JIT, inline="always")
def _culled_pasted_rays(data, s, grid, mark, bit, scratch, keep_q, buf):
    """Culling: the rays of Q of sweep s one by one, stopped by another object's voxel or by a
    real endpoint's (the stamp mark); the voxels before are free, a kept ray's endpoint occupied."""
    o = data.origins[s]
    q0 = data.q_off[s]
    for i in range(q0, data.q_off[s + 1]):
        k = data.pasted_object[i] + 1
        m = trace(o[0], o[1], o[2], data.pasted[i, 0], data.pasted[i, 1], data.pasted[i, 2], grid.res, grid.inv_res,
                  grid.lo, grid.dims, buf)
        stopped = False
        for j in range(m):
            u = np.uint64(buf[j])
            b = scratch.blocker_q[u]
            if b != NO_BLOCKER and b != k:
                stopped = True
                break
            if scratch.p_stamp[u] == mark and b == NO_BLOCKER:  # a real endpoint's voxel
                stopped = True  # the voxel it stops at keeps what the other rays made it
                break
            scratch.plane[u] |= bit
        v = scratch.end_q[i - q0]
        if not stopped and v != NO_VOXEL:
            scratch.occ[v] |= bit
        keep_q[i] = not stopped


@nb.njit(**JIT, inline="always")
def _settle_sweep(data, s, bit, n_drilled, n_stopped, scratch, keep_p, keep_q):
    """The end of sweep s: drilled voxels free (their occupied bit cleared); a stopped real ray, and
    every pasted one, kept where its voxel ends occupied; the blockers cleared for the next sweep."""
    for t in range(n_drilled):
        u = np.uint64(scratch.drilled_list[t])
        scratch.occ[u] &= ~bit
        scratch.drilled[u] = False
    p0, q0 = data.p_off[s], data.q_off[s]
    for t in range(n_stopped):
        i = scratch.stopped[t]
        v = scratch.end_p[i - p0]
        if v != NO_VOXEL:
            keep_p[i] = (scratch.occ[v] & bit) != 0
    for i in range(q0, data.q_off[s + 1]):
        v = scratch.end_q[i - q0]
        if v != NO_VOXEL:
            keep_q[i] = (scratch.occ[v] & bit) != 0
            scratch.blocker_q[v] = NO_BLOCKER


@ngjit
def _augmented_sweeps(data, grid, mode, base, scratch, keep_p, keep_q, first, last):
    """Alg. 1 on sweeps [first, last) (at most PLANE_SWEEPS) into their bits of the label planes,
    which the caller then flushes into counts or codes: occ, a kept real endpoint or a reached
    pasted one lies here (occupied); plane, a ray crossed it (free where occ is not set). Alg. 1
    departs from that rule only where a pasted ray drilled a real endpoint's voxel (never a pasted
    endpoint's, which blocks it): it is free, its occupied bit cleared at the sweep's end. So a ray
    that cannot meet a pasted voxel (its segment misses the boxes of every object's pasted voxels),
    most of them, costs what it costs the temporal raycast: its walk and one bit. Per sweep s, the
    real endpoints are stamped base + s + 1 when culling.

    The phases are inlined and the walks called here: a kernel that calls another links and
    optimises the callee's code again, and a walk inlined into an inlined phase compiles slowly."""
    n_obj = data.pasted_object.max() + 1 if data.pasted_object.shape[0] else 0
    boxes = np.empty((n_obj, 6), np.float64)
    buf = ray_buffer(grid.dims)
    for s in range(first, last):
        mark = base + s + 1
        bit = scratch.plane.dtype.type(1 << (s % PLANE_SWEEPS))
        o = data.origins[s]
        p0, p1, q0, q1 = data.p_off[s], data.p_off[s + 1], data.q_off[s], data.q_off[s + 1]
        _block_pasted_endpoints(data, s, grid, scratch.blocker_q, scratch.end_q)
        # naive and drilling: the pasted rays first, in lanes, object by object, each until another
        # object's pasted voxel; the free bits of the sweep are theirs alone until the real
        # endpoints are sorted, which is how drilled points are found
        if mode != CULLING and q1 > q0:
            q_start = _pasted_rays_by_object(data, s, n_obj, scratch)
            for j in range(n_obj):
                if q_start[j + 1] == q_start[j]:
                    continue
                n_own = _lift_own_blockers(data, s, j, q_start, scratch)
                walk_until_blocked(o, data.pasted, scratch.q_rays, q_start[j], q_start[j + 1], grid, scratch.plane,
                                   bit, scratch.blocker_q, scratch.q_blocked)
                for t in range(n_own):
                    scratch.blocker_q[scratch.own[t]] = j + 1
            _keep_reached_pasted(data, s, bit, scratch, keep_q)
        object_boxes(data.pasted, data.pasted_object, q0, q1, grid.res, grid.inv_res, BOX_MARGIN, boxes)
        any_box = (boxes[:, 3] >= boxes[:, 0]).any()
        if any_box:
            rays_meet_boxes(data.points, p0, p1, o, boxes, scratch.meets)
        n_plain, n_meet, n_drilled = _sort_real_rays(data, s, grid, mode, mark, bit, any_box, scratch, keep_p)
        # both in lanes; the meeting rays mark free up to the first pasted voxel, where they stop
        walk_marking(o, data.points, scratch.plain, 0, n_plain, grid, scratch.plane, bit)
        scratch.blocked[:n_meet] = False
        walk_until_blocked(o, data.points, scratch.meeting, 0, n_meet, grid, scratch.plane, bit, scratch.blocker_q,
                           scratch.blocked)
        n_stopped = _stopped_meeting_rays(data, s, n_meet, bit, scratch, keep_p)
        if mode == CULLING:
            _culled_pasted_rays(data, s, grid, mark, bit, scratch, keep_q, buf)
        _settle_sweep(data, s, bit, n_drilled, n_stopped, scratch, keep_p, keep_q)


class AugmentScratch:
    """The per-voxel stamps, blockers and label planes of :func:`augmented_counts`, kept between
    calls (one per loader process): stamps grow by the sweeps of each call, and the rest is left
    cleared, so nothing is zeroed per call. Small dtypes, as the walks touch them at random (45 MB
    at the paper grid, and 20 MB for the list of a sweep's drilled voxels, touched only as far as
    it is used)."""

    MAX_MARK = np.iinfo(np.uint16).max - 1

    def __init__(self, grid: Grid) -> None:
        n_vox = int(np.prod(grid.shape))
        self.shape = grid.shape
        self.blocker_q = np.zeros(n_vox, np.int16)  # object + 1, or -1 for a voxel of several objects
        self.p_stamp = np.zeros(n_vox, np.uint16)  # culling: a real endpoint of the stamped sweep lies here
        self.drilled = np.zeros(n_vox, np.bool_)
        self.drilled_list = np.empty(n_vox, np.int32)
        self.plane = np.zeros(n_vox, np.uint16)  # a bit a sweep: marked free by a ray
        self.occ = np.zeros(n_vox, np.uint16)  # a bit a sweep: occupied
        self.base = 0
        self._lists = (np.empty((4, 0), np.int64), np.empty((2, 0), np.bool_), np.empty((3, 0), np.int64),
                       np.empty(0, np.bool_))

    def kernel_scratch(self, n_points: int, n_pasted: int) -> FullScratch:
        """The kernel's arrays, its per-sweep lists long enough for sweeps of at most n_points real
        and n_pasted pasted points (grown by half again when a sweep needs more, and kept, so that
        a call touches no fresh page, whose fault is dear; figures: bench/README.md)."""
        ray_lists, ray_flags, q_lists, q_flags = self._lists
        if ray_lists.shape[1] < n_points:
            size = n_points + n_points // 2
            ray_lists, ray_flags = np.empty((4, size), np.int64), np.empty((2, size), np.bool_)
        if q_lists.shape[1] < n_pasted:
            size = n_pasted + n_pasted // 2
            q_lists, q_flags = np.empty((3, size), np.int64), np.empty(size, np.bool_)
        self._lists = (ray_lists, ray_flags, q_lists, q_flags)
        return FullScratch(self.blocker_q, self.p_stamp, self.drilled, self.drilled_list, self.plane, self.occ,
                           *ray_lists, *ray_flags, *q_lists, q_flags)

    def marks(self, n_sweeps: int) -> int:
        """The base of this call's stamps; the stamps are cleared when they would overflow."""
        if self.base + n_sweeps > self.MAX_MARK:
            self.p_stamp[:] = 0
            self.base = 0
        base, self.base = self.base, self.base + n_sweeps
        return base


@dataclass(frozen=True)
class AugmentedCounts:
    """Alg. 1 over a sample's sweeps: the summed counts and, per sweep, which points survive."""

    counts: TemporalCounts
    keep_points: list[np.ndarray]  # bool (N_s,) per sweep
    keep_pasted: list[np.ndarray]  # bool (M_s,) per sweep


def augmented_counts(sweeps: Sequence[np.ndarray], removed: Sequence[np.ndarray], pasted: Sequence[np.ndarray],
                     pasted_objects: Sequence[np.ndarray], origins: np.ndarray, grid: Grid, mode: str = "drilling",
                     scratch: AugmentScratch | None = None) -> AugmentedCounts:
    """Alg. 1 (the module docstring) on every sweep, each cast from its own origin: sweeps[s]
    (N_s, >=3) with ``removed[s]`` (N_s,) bool left out (naive pasting drops them), the pasted
    points pasted[s] (M_s, >=3) of objects pasted_objects[s]; the labels summed as hits and misses
    and, per sweep, which points survive. One pass that touches only the voxels the rays visit;
    ``scratch`` is kept between calls (a new one costs a full-grid allocation)."""
    n_vox = int(np.prod(grid.shape))
    hits = np.zeros(n_vox, np.uint8)
    misses = np.zeros(n_vox, np.uint8)
    keep_p, keep_q = _augmented(sweeps, removed, pasted, pasted_objects, origins, grid, mode, scratch, hits, misses,
                                None, 0, 0)
    return AugmentedCounts(TemporalCounts(hits.reshape(grid.shape), misses.reshape(grid.shape)), keep_p, keep_q)


def codes_hold(n_sweeps: int, hit_step: int, miss_step: int) -> bool:
    """Whether :func:`augmented_codes` takes n_sweeps for codes hits * hit_step + misses *
    miss_step: one word of label planes, and fields the counts cannot overflow (a byte, misses
    below one hit step)."""
    return (n_sweeps <= PLANE_SWEEPS and 0 < miss_step < hit_step and n_sweeps * hit_step <= 255
            and n_sweeps * miss_step < hit_step)


def augmented_codes(sweeps: Sequence[np.ndarray], removed: Sequence[np.ndarray], pasted: Sequence[np.ndarray],
                    pasted_objects: Sequence[np.ndarray], origins: np.ndarray, grid: Grid, hit_step: int,
                    miss_step: int, mode: str = "drilling", scratch: AugmentScratch | None = None
                    ) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """:func:`augmented_counts` as one uint8 code a voxel, hits * hit_step + misses * miss_step
    (the caller's encoding: hit_step > miss_step > 0), written once from the label planes: no
    count volumes, no zeroing and no encoding pass (figures: bench/README.md). At most
    PLANE_SWEEPS sweeps, and no more than the codes can hold the counts of.
    Returns the (Z, Y, X) codes and the keep masks of the original and the pasted points, per
    sweep."""
    n = len(sweeps)
    if n > PLANE_SWEEPS:
        raise ValueError(f"augmented_codes takes at most {PLANE_SWEEPS} sweeps, got {n}")
    if not codes_hold(n, hit_step, miss_step):
        raise ValueError(f"codes of hits * {hit_step} + misses * {miss_step} cannot hold the counts of {n} sweeps "
                         "in a byte; use augmented_counts")
    codes = np.empty(int(np.prod(grid.shape)), np.uint8)  # every voxel written by the flush (one sweep at least)
    keep_p, keep_q = _augmented(sweeps, removed, pasted, pasted_objects, origins, grid, mode, scratch, None, None,
                                codes, hit_step, miss_step)
    return codes.reshape(grid.shape), keep_p, keep_q


def _augmented(sweeps, removed, pasted, pasted_objects, origins, grid, mode, scratch, hits, misses, codes, hit_step,
               miss_step) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The checks and the kernel call of both (into hits and misses, or into codes when not None):
    the keep masks per sweep."""
    code = int(Mode.parse(mode))
    p, p_off, orig = _stack_sweeps(sweeps, origins)
    if len(pasted) != len(sweeps) or len(pasted_objects) != len(sweeps) or len(removed) != len(sweeps):
        raise ValueError("removed, pasted and pasted_objects need one entry per sweep")
    q_list = [as_points(q, f"pasted points of sweep {i}") for i, q in enumerate(pasted)]
    q_off = np.zeros(len(q_list) + 1, dtype=np.int64)
    q_off[1:] = np.cumsum([len(q) for q in q_list])
    q = np.concatenate([q[:, :3] for q in q_list]) if q_off[-1] else np.zeros((0, 3), np.float32)
    obj = np.concatenate([np.asarray(o, np.int64).reshape(-1) for o in pasted_objects])
    if obj.shape[0] != q.shape[0]:
        raise ValueError(f"pasted_objects have {obj.shape[0]} entries for {q.shape[0]} pasted points")
    if len(obj) and not 0 <= obj.min() <= obj.max() < np.iinfo(np.int16).max:
        raise ValueError("pasted object numbers must lie in [0, 32766]")
    skip = np.concatenate([np.asarray(r, np.bool_).reshape(-1) for r in removed]) if len(p) else np.zeros(0, np.bool_)
    if skip.shape[0] != p.shape[0]:
        raise ValueError(f"removed has {skip.shape[0]} entries for {p.shape[0]} points")
    if scratch is None or scratch.shape != grid.shape:
        scratch = AugmentScratch(grid)
    keep_p = np.zeros(p.shape[0], np.bool_)
    keep_q = np.zeros(q.shape[0], np.bool_)
    data = AugmentInputs(p, p_off, skip, q, q_off, obj, orig)
    work = scratch.kernel_scratch(int(np.diff(p_off).max()), int(np.diff(q_off).max()))
    base = scratch.marks(len(sweeps))
    kgrid = kernel_grid(grid)
    for first in range(0, len(sweeps), PLANE_SWEEPS):  # the sweeps a word of the label planes holds
        _augmented_sweeps(data, kgrid, code, base, work, keep_p, keep_q, first, min(len(sweeps), first + PLANE_SWEEPS))
        if codes is None:
            _flush_planes(work.plane, work.occ, hits, misses)
        else:
            _flush_codes(work.plane, work.occ, codes, hit_step, miss_step)
    return ([keep_p[p_off[i]:p_off[i + 1]] for i in range(len(sweeps))],
            [keep_q[q_off[i]:q_off[i + 1]] for i in range(len(sweeps))])


def instantaneous_visibility(points: np.ndarray, origin: np.ndarray, grid: Grid,
                             threads: int | None = None) -> np.ndarray:
    """Visibility of one sweep: int8 (nz, ny, nx), occupied 1 / unknown 0 / free -1.

    points (N, >=3) in metres in the grid's frame (only x, y, z are used); origin (3,) the
    sensor position in the same frame. ``threads`` splits the rays (default: numba's count).
    """
    pts, o = as_points(points, "points"), as_origin(origin)
    res, lo, dims = grid_args(grid)
    out = np.empty(int(np.prod(grid.shape)), dtype=np.int8)  # zeroed by the kernel's threads
    n_threads = threads or nb.get_num_threads()
    n_up = 0
    if n_threads > 1:  # (one thread walks the points in their order)
        pts_by_side = _stack_buffer(len(pts))
        n_up = _halves_by_y(pts, o[1], pts_by_side)
        pts = pts_by_side
    _instantaneous_kernel(pts, o, kernel_grid(grid), _thread_shares(n_threads, len(pts), n_up, o[1], res, lo, dims),
                          out)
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

    def labels(self) -> np.ndarray:
        """int8 labels of the counts of one sweep: OCCUPIED where hit, FREE where missed."""
        return np.where(self.hits > 0, OCCUPIED, np.where(self.misses > 0, FREE, UNKNOWN)).astype(np.int8)


def _stack_sweeps(sweeps: Sequence[np.ndarray], origins: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if len(sweeps) == 0:
        raise ValueError("temporal occupancy needs at least one sweep")
    if len(sweeps) > MAX_SWEEPS:
        raise ValueError(f"at most {MAX_SWEEPS} sweeps per sample (int8 stamps), got {len(sweeps)}")
    orig = np.asarray(origins, dtype=np.float64)
    if orig.shape != (len(sweeps), 3) or not np.isfinite(orig).all():
        raise ValueError(f"origins must be ({len(sweeps)}, 3) finite, got shape {orig.shape}")
    pts = [as_points(s, f"sweep {i}") for i, s in enumerate(sweeps)]
    offsets = np.zeros(len(pts) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(p) for p in pts])
    stacked = _stack_buffer(int(offsets[-1]))
    for p, a in zip(pts, offsets[:-1], strict=True):
        _copy_xyz(p, stacked, a)
    return stacked, offsets, np.ascontiguousarray(orig.astype(np.float32))


@ngjit
def _copy_xyz(points, out, start):
    """out[start + i] = points[i, :3]. (A loop into the kept stack, not numpy's copy of the strided
    (N, 5) rows into a new array, which is slower: see :func:`_stack_buffer`.)"""
    for i in range(points.shape[0]):
        for a in range(3):
            out[start + i, a] = points[i, a]


_STACK_KEPT_MAX = 2_000_000  # points: the largest stack kept between calls (24 MB)
_kept = threading.local()  # the scratch arrays kept per calling thread: the stack, the bit planes


def _stack_buffer(n: int) -> np.ndarray:
    """Room for n stacked points (n, 3) float32, valid until the calling thread's next call: the
    kernels read it only during the call. Kept per thread up to _STACK_KEPT_MAX points, as fresh
    pages cost more than the copy into them."""
    if n > _STACK_KEPT_MAX:
        return np.empty((n, 3), np.float32)
    kept = getattr(_kept, "stack", None)
    if kept is None or kept.shape[0] < n:
        kept = np.empty((min(_STACK_KEPT_MAX, max(n, 3 * n // 2)), 3), np.float32)
        _kept.stack = kept
    return kept[:n]


def temporal_counts(sweeps: Sequence[np.ndarray], origins: np.ndarray, grid: Grid,
                    threads: int | None = None) -> TemporalCounts:
    """Hit and miss counts over sweeps, each cast from its own origin (all in the grid's frame).

    The unclamped log-odds are a function of the counts, so they are exact and independent of
    the sweeps' order. With more than one thread, the sweeps are shared among the threads.
    """
    n_vox = int(np.prod(grid.shape))
    hits = np.zeros(n_vox, dtype=np.uint8)
    misses = np.zeros(n_vox, dtype=np.uint8)
    _temporal(sweeps, origins, grid, threads, hits, misses, None, 0, 0)
    return TemporalCounts(hits.reshape(grid.shape), misses.reshape(grid.shape))


def temporal_codes(sweeps: Sequence[np.ndarray], origins: np.ndarray, grid: Grid, hit_step: int, miss_step: int,
                   threads: int | None = None) -> np.ndarray:
    """:func:`temporal_counts` as one uint8 code a voxel, hits * hit_step + misses * miss_step (the
    store's form), summed straight from the sweeps' bit planes: one volume, and no encoding pass
    (faster than the counts and their encoding; figures: bench/README.md). At most as many sweeps
    as the codes hold (:func:`codes_hold`)."""
    if not codes_hold(len(sweeps), hit_step, miss_step):
        raise ValueError(f"codes of hits * {hit_step} + misses * {miss_step} cannot hold the counts of {len(sweeps)} "
                         "sweeps in a byte; use temporal_counts")
    codes = np.zeros(int(np.prod(grid.shape)), dtype=np.uint8)
    _temporal(sweeps, origins, grid, threads, None, None, codes, hit_step, miss_step)
    return codes.reshape(grid.shape)


def _temporal(sweeps, origins, grid, threads, hits, misses, codes, hit_step, miss_step) -> None:
    """The temporal kernel's passes over the sweeps, into hits and misses, or into codes (not None)."""
    pts, offsets, orig = _stack_sweeps(sweeps, origins)
    kgrid = kernel_grid(grid)
    n_chunks = max(1, min(threads or nb.get_num_threads(), len(sweeps)))
    n_vox = int(np.prod(grid.shape))
    # a sweep a bit: bytes where a chunk's sweeps fit (half the memory the walks touch at random;
    # figures: bench/README.md), else uint16 words, in passes of as many sweeps as the words hold
    dtype = np.dtype(np.uint8 if -(-len(sweeps) // n_chunks) <= 8 else np.uint16)
    free, occ = _bit_planes(n_chunks, n_vox, dtype)
    per_pass = 8 * dtype.itemsize * n_chunks
    for first in range(0, len(sweeps), per_pass):
        last = min(len(sweeps), first + per_pass)
        _sweeps_into_planes(pts[offsets[first]:offsets[last]], offsets[first:last + 1] - offsets[first],
                            orig[first:last], kgrid, free, occ)
        if codes is None:
            _planes_into_counts(free, occ, hits, misses)
        else:
            _planes_into_codes(free, occ, codes, hit_step, miss_step)


def _bit_planes(n_chunks: int, n_vox: int, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray]:
    """The temporal kernel's zeroed bit planes, kept per calling thread and shape: the kernel leaves
    them zero, and fresh pages cost more than the walk's work on them."""
    if not hasattr(_kept, "planes"):
        _kept.planes = {}
    shape = (n_chunks, n_vox, dtype)
    if shape not in _kept.planes:
        _kept.planes[shape] = (np.zeros(shape[:2], dtype), np.zeros(shape[:2], dtype))
    return _kept.planes[shape]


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
    res, lo, dims = grid_args(grid)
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
    :func:`augmented_counts` of the one sweep: its hits are the occupied voxels, its misses the
    free ones.
    """
    p = as_points(points, "points")
    out = augmented_counts([p], [np.zeros(len(p), np.bool_)], [pasted], [pasted_object],
                           as_origin(origin).astype(np.float64)[None], grid, mode)
    return AugmentedSweep(out.counts.labels(), out.keep_points[0], out.keep_pasted[0])
