"""A simulated Velodyne HDL-32E: exact ray-primitive hits against oriented boxes and the ground.

Kernels are pure numba functions of arrays. Rays are grouped in azimuth columns of 32 beams
(ray index = column * 32 + beam); each column only tests the boxes whose azimuth interval, seen
from the sensor, covers it, which is what makes a 35,000-ray sweep against hundreds of boxes cheap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)
N_AZIMUTH = 1085
N_BEAMS = len(ELEVATIONS_DEG)
MAX_RANGE = 100.0  # the HDL-32E's rated range; the real sweep in shared/ reaches 103 m
RANGE_NOISE = 0.02  # m, one sigma
DROPOUT = 0.03  # fraction of returns lost at random
# Reflectivity per material (index from world.py): ground, building, wall, pole, vehicle,
# person, cycle, cone, barrier. Cones and barriers are retro-reflective.
REFLECTIVITY = np.array([8.0, 25.0, 30.0, 20.0, 45.0, 18.0, 35.0, 120.0, 90.0])

NO_HIT = -1
GROUND_HIT = -2


@dataclass(frozen=True)
class LidarSweep:
    """One simulated revolution in the sensor frame."""

    points: np.ndarray  # (N, 5) float32: x, y, z, intensity, ring index
    hit_box: np.ndarray  # (N,) int: index of the box each point lies on, GROUND_HIT for ground


def beam_directions(azimuth_offset: float) -> np.ndarray:
    """(N_AZIMUTH * N_BEAMS, 3) unit ray directions in the sensor frame, column-major."""
    az = azimuth_offset + 2.0 * np.pi * np.arange(N_AZIMUTH) / N_AZIMUTH
    el = np.radians(ELEVATIONS_DEG)
    ca, sa = np.cos(az)[:, None], np.sin(az)[:, None]
    ce, se = np.cos(el)[None, :], np.sin(el)[None, :]
    dirs = np.stack(np.broadcast_arrays(ca * ce, sa * ce, np.ones_like(ca) * se), axis=-1)
    return np.ascontiguousarray(dirs.reshape(-1, 3))


@nb.njit(cache=True, nogil=True)
def _ray_box(ox, oy, oz, dx, dy, dz, box) -> float:
    """Entry distance of a ray into an oriented box (x, y, z, w, l, h, yaw), inf if missed."""
    c, s = math.cos(box[6]), math.sin(box[6])
    px, py, pz = ox - box[0], oy - box[1], oz - box[2]
    # into the box frame: x along the length, y along the width
    lx, ly = c * px + s * py, -s * px + c * py
    ldx, ldy = c * dx + s * dy, -s * dx + c * dy
    half = (box[4] * 0.5, box[3] * 0.5, box[5] * 0.5)
    o = (lx, ly, pz)
    d = (ldx, ldy, dz)
    t0, t1 = -math.inf, math.inf
    for a in range(3):
        if abs(d[a]) < 1e-12:
            if abs(o[a]) > half[a]:
                return math.inf
        else:
            ta = (-half[a] - o[a]) / d[a]
            tb = (half[a] - o[a]) / d[a]
            if ta > tb:
                ta, tb = tb, ta
            t0 = max(t0, ta)
            t1 = min(t1, tb)
    if t0 > t1 or t0 <= 0.0:
        return math.inf
    return t0


@nb.njit(cache=True, nogil=True, parallel=True)
def cast_sweep(origin, dirs, boxes, col_ptr, col_idx, ground_z, max_range):
    """Nearest hit of every ray.

    origin (3,), dirs (R, 3) unit vectors in the world frame, boxes (K, 7), columns in CSR form
    (col_ptr (C+1,), col_idx): returns the hit distance (R,) (inf: no return within max_range)
    and the hit (R,): a box index, GROUND_HIT or NO_HIT.
    """
    n = dirs.shape[0]
    dist = np.full(n, np.inf)
    hit = np.full(n, NO_HIT, dtype=np.int64)
    n_beams = n // (col_ptr.shape[0] - 1)
    for r in nb.prange(n):
        col = r // n_beams
        dx, dy, dz = dirs[r, 0], dirs[r, 1], dirs[r, 2]
        best, best_id = max_range, NO_HIT
        if dz < 0.0:
            tg = (ground_z - origin[2]) / dz
            if tg < best:
                best, best_id = tg, GROUND_HIT
        for j in range(col_ptr[col], col_ptr[col + 1]):
            k = col_idx[j]
            t = _ray_box(origin[0], origin[1], origin[2], dx, dy, dz, boxes[k])
            if t < best:
                best, best_id = t, k
        if best_id != NO_HIT:
            dist[r] = best
            hit[r] = best_id
    return dist, hit


@nb.njit(cache=True, nogil=True, parallel=True)
def count_group_rays(origin, dirs, boxes, group_ptr, group_boxes, col_ptr, col_idx, max_range):
    """For each group of boxes (an actor's parts; CSR group_ptr (G+1,), group_boxes), how many
    rays would hit one of them if the group stood alone (within max_range)."""
    n_cols = col_ptr.shape[0] - 1
    n_beams = dirs.shape[0] // n_cols
    counts = np.zeros(group_ptr.shape[0] - 1, dtype=np.int64)
    for g in nb.prange(group_ptr.shape[0] - 1):
        first, last = group_ptr[g], group_ptr[g + 1]
        for col in range(n_cols):
            member = False
            for j in range(col_ptr[col], col_ptr[col + 1]):
                for m in range(first, last):
                    if col_idx[j] == group_boxes[m]:
                        member = True
                if member:
                    break
            if not member:
                continue
            for b in range(n_beams):
                r = col * n_beams + b
                for m in range(first, last):
                    t = _ray_box(origin[0], origin[1], origin[2], dirs[r, 0], dirs[r, 1], dirs[r, 2],
                                 boxes[group_boxes[m]])
                    if t < max_range:
                        counts[g] += 1
                        break
    return counts


@nb.njit(cache=True, nogil=True)
def _fill_columns(first, last, n_cols):
    """CSR lists of boxes per column from inclusive column ranges (may wrap past n_cols)."""
    counts = np.zeros(n_cols + 1, dtype=np.int64)
    for k in range(first.shape[0]):
        if first[k] < 0:
            continue
        for c in range(first[k], last[k] + 1):
            counts[c % n_cols + 1] += 1
    ptr = np.cumsum(counts)
    idx = np.empty(ptr[-1], dtype=np.int64)
    fill = ptr[:-1].copy()
    for k in range(first.shape[0]):
        if first[k] < 0:
            continue
        for c in range(first[k], last[k] + 1):
            idx[fill[c % n_cols]] = k
            fill[c % n_cols] += 1
    return ptr, idx


def box_columns(origin: np.ndarray, yaw_sensor: float, azimuth_offset: float,
                boxes: np.ndarray, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Which boxes each azimuth column must test: CSR (col_ptr (C+1,), col_idx)."""
    step = 2.0 * np.pi / N_AZIMUTH
    k = boxes.shape[0]
    first = np.full(k, -1, dtype=np.int64)
    last = np.full(k, -1, dtype=np.int64)
    if k:
        c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        hl, hw = boxes[:, 4] / 2, boxes[:, 3] / 2
        sx = np.array([1, 1, -1, -1])[None, :]
        sy = np.array([1, -1, -1, 1])[None, :]
        cx = boxes[:, :1] + sx * hl[:, None] * c[:, None] - sy * hw[:, None] * s[:, None] - origin[0]
        cy = boxes[:, 1:2] + sx * hl[:, None] * s[:, None] + sy * hw[:, None] * c[:, None] - origin[1]
        centre = np.arctan2(boxes[:, 1] - origin[1], boxes[:, 0] - origin[0])
        rel = np.angle(np.exp(1j * (np.arctan2(cy, cx) - centre[:, None])))
        dist = np.hypot(boxes[:, 0] - origin[0], boxes[:, 1] - origin[1])
        radius = np.hypot(hl, hw)
        near = dist <= radius + 0.5  # the sensor is close to or inside the footprint: all columns
        a_lo = centre + rel.min(axis=1) - yaw_sensor - azimuth_offset
        a_hi = centre + rel.max(axis=1) - yaw_sensor - azimuth_offset
        lo = np.floor(a_lo / step).astype(np.int64) - 1
        hi = np.ceil(a_hi / step).astype(np.int64) + 1
        shift = np.floor_divide(lo, N_AZIMUTH) * N_AZIMUTH
        lo, hi = lo - shift, hi - shift
        lo[near], hi[near] = 0, N_AZIMUTH - 1
        in_range = dist - radius < max_range
        first[in_range], last[in_range] = lo[in_range], np.minimum(hi[in_range], lo[in_range] + N_AZIMUTH - 1)
    return _fill_columns(first, last, N_AZIMUTH)


@dataclass(frozen=True)
class RayTrace:
    """Every ray of one revolution and its nearest hit, before noise and dropout."""

    sensor_xyz: np.ndarray  # (3,) world
    local_dirs: np.ndarray  # (R, 3) sensor frame
    world_dirs: np.ndarray  # (R, 3) world frame
    dist: np.ndarray  # (R,) metres, inf where nothing is hit
    hit: np.ndarray  # (R,) box index, GROUND_HIT or NO_HIT
    col_ptr: np.ndarray
    col_idx: np.ndarray


def trace_sweep(sensor_xyz: np.ndarray, sensor_yaw: float, azimuth_offset: float,
                boxes: np.ndarray, ground_z: float = 0.0) -> RayTrace:
    """Cast one revolution from a sensor at sensor_xyz (world), its x axis at sensor_yaw (rad)."""
    local = beam_directions(azimuth_offset)
    c, s = np.cos(sensor_yaw), np.sin(sensor_yaw)
    world = np.ascontiguousarray(
        np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], 1)
    )
    origin = np.asarray(sensor_xyz, np.float64)
    boxes = np.ascontiguousarray(boxes, np.float64)
    col_ptr, col_idx = box_columns(origin, sensor_yaw, azimuth_offset, boxes, MAX_RANGE)
    dist, hit = cast_sweep(origin, world, boxes, col_ptr, col_idx, ground_z, MAX_RANGE)
    return RayTrace(origin, local, world, dist, hit, col_ptr, col_idx)


def sweep_points(rng: np.random.Generator, trace: RayTrace, materials: np.ndarray) -> LidarSweep:
    """Returns with range noise, dropout and intensity; ``materials`` (K,) per box."""
    keep = (trace.hit != NO_HIT) & (rng.random(trace.hit.shape[0]) >= DROPOUT)
    rays = np.flatnonzero(keep)
    r = trace.dist[rays] + rng.normal(0.0, RANGE_NOISE, size=rays.shape[0])
    xyz = trace.local_dirs[rays] * r[:, None]
    hit = trace.hit[rays]
    mat = np.where(hit == GROUND_HIT, 0, materials[np.maximum(hit, 0)])
    intensity = REFLECTIVITY[mat] * np.exp(-r / 80.0) * rng.uniform(0.7, 1.3, size=rays.shape[0])
    ring = (rays % N_BEAMS).astype(np.float64)
    points = np.concatenate([xyz, np.clip(intensity, 0, 255)[:, None], ring[:, None]], axis=1)
    return LidarSweep(points.astype(np.float32), hit)


def visible_fraction(trace: RayTrace, boxes: np.ndarray, owner: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Per target object: the fraction of the rays that would hit it alone that hit it first.

    An object is the boxes whose ``owner`` (K,) is its index (an actor's parts). This is the rule
    behind the visibility token; noise and dropout do not enter. Targets no ray reaches get 0.
    """
    targets = np.asarray(targets, np.int64)
    members = [np.flatnonzero(owner == t) for t in targets]
    group_ptr = np.concatenate([[0], np.cumsum([len(m) for m in members])]).astype(np.int64)
    group_boxes = np.concatenate([*members, np.zeros(0, np.int64)]).astype(np.int64)
    alone = count_group_rays(trace.sensor_xyz, trace.world_dirs, np.ascontiguousarray(boxes, np.float64),
                             group_ptr, group_boxes, trace.col_ptr, trace.col_idx, MAX_RANGE)
    hit = trace.hit[trace.hit >= 0]
    seen = np.bincount(owner[hit][owner[hit] >= 0], minlength=int(targets.max(initial=-1)) + 1)[targets]
    return np.where(alone > 0, seen / np.maximum(alone, 1), 0.0)


def box_returns(origins: np.ndarray, boxes: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per origin (S, 3), the noiseless returns of boxes (K, 7) alone, no ground: the points
    (M_s, 3) float32 and which box each hit (M_s,). Pasted objects for tests and benchmarks."""
    points, owners = [], []
    for origin in np.asarray(origins, np.float64):
        trace = trace_sweep(origin, 0.0, 0.0, boxes, ground_z=-1e6)
        hit = trace.hit >= 0
        points.append((origin + trace.world_dirs[hit] * trace.dist[hit][:, None]).astype(np.float32))
        owners.append(trace.hit[hit].astype(np.int64))
    return points, owners
