"""Reading LiDAR sweeps and assembling the points of one sample."""

from __future__ import annotations

from pathlib import Path

import numpy as np

POINT_DIMS = 5  # x, y, z, intensity, ring index (nuScenes .pcd.bin)


class SweepError(ValueError):
    """A sweep file that cannot be used; the message names the file."""


def load_sweep(path: str | Path, dims: int = POINT_DIMS) -> np.ndarray:
    """(N, dims) float32 points of a .pcd.bin file, checked for a whole number of points."""
    path = Path(path)
    if not path.exists():
        raise SweepError(f"{path}: missing sweep file")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size == 0 or raw.size % dims:
        raise SweepError(f"{path}: truncated or not a {dims}-column float32 .pcd.bin "
                         f"({path.stat().st_size} bytes)")
    return raw.reshape(-1, dims)


def drop_near_sensor(points: np.ndarray, radius: float) -> np.ndarray:
    """Drops |x| < r and |y| < r (ego-body returns and no-returns), as the devkit does."""
    near = (np.abs(points[:, 0]) < radius) & (np.abs(points[:, 1]) < radius)
    return points[~near]


def drop_non_finite(points: np.ndarray) -> tuple[np.ndarray, int]:
    """The finite points and how many were dropped."""
    ok = np.isfinite(points).all(axis=1)
    return points[ok], int((~ok).sum())


def transform(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Applies a 4x4 rigid transform to the xyz of points (N, >=3); other columns are kept."""
    out = points.astype(np.float64, copy=True)
    out[:, :3] = points[:, :3].astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
    return out.astype(points.dtype)


def moved_copies(points: np.ndarray, n: int, step: float = 0.5, yaw_deg: float = 0.5
                 ) -> tuple[list[np.ndarray], np.ndarray]:
    """A sequence of n sweeps built from one, as if the sensor had driven backwards along y.

    Sweep s is the same cloud seen from an origin s * step metres behind and s * yaw_deg turned,
    expressed in the first sweep's frame. Returns the sweeps (float32) and origins (n, 3).
    For tests and benchmarks on one real sweep.
    """
    sweeps, origins = [], []
    for s in range(n):
        a = np.radians(yaw_deg * s)
        m = np.eye(4)
        m[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        m[1, 3] = -step * s
        sweeps.append(transform(points, m).astype(np.float32))
        origins.append(m[:3, 3])
    return sweeps, np.array(origins)


def load_sample_sweeps(files: list[str], transforms: np.ndarray, dts: np.ndarray, near_radius: float
                       ) -> tuple[list[np.ndarray], np.ndarray, int]:
    """The sweeps of one sample in the keyframe lidar frame, keyframe first.

    Each sweep (N, 5): x, y, z, intensity, dt. Points near the sensor are dropped in the sweep's
    own frame, non-finite ones everywhere (and counted). Returns (sweeps, origins (S, 3), dropped).
    """
    sweeps, origins, dropped = [], [], 0
    for path, matrix, dt in zip(files, transforms, dts, strict=True):
        points, bad = drop_non_finite(load_sweep(path))
        dropped += bad
        points = drop_near_sensor(points, near_radius)
        moved = transform(points, matrix)
        moved[:, 4] = dt  # the ring index is not used downstream; the time lag is
        sweeps.append(moved)
        origins.append(matrix[:3, 3])
    return sweeps, np.asarray(origins, dtype=np.float64).reshape(-1, 3), dropped
