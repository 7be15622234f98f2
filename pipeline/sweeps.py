"""Reading LiDAR sweeps and assembling the points of one sample."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numba as nb
import numpy as np
from wysiwyg.pipeline.nuscenes_index import SampleIndex, as_text

POINT_DIMS = 5  # x, y, z, intensity, ring index (nuScenes .pcd.bin)
# the columns of a sample's points (keyframe lidar frame): the file's, the ring index replaced by
# the sweep's time lag
X, Y, Z, INTENSITY, DT = range(5)
SAMPLE_COLUMNS = ("x", "y", "z", "intensity", "dt")
NETWORK_COLUMNS = (X, Y, Z, DT)  # the detector's point features


class SweepError(ValueError):
    """A sweep file that cannot be used; the message names the file."""


def load_sweep(path: str | Path, dims: int = POINT_DIMS) -> np.ndarray:
    """(N, dims) float32 points of a .pcd.bin file, checked for a whole number of points."""
    path = Path(path)
    if not path.exists():
        raise SweepError(f"{path}: missing sweep file")
    size = path.stat().st_size
    point_bytes = dims * np.dtype(np.float32).itemsize
    # the file's bytes, not the floats read: np.fromfile drops a trailing partial float
    if size == 0 or size % point_bytes:
        raise SweepError(f"{path}: truncated or not a {dims}-column float32 .pcd.bin ({size} bytes, not a "
                         f"whole number of {point_bytes}-byte points); download the file again")
    return np.fromfile(path, dtype=np.float32).reshape(-1, dims)


def drop_near_sensor(points: np.ndarray, radius: float) -> np.ndarray:
    """Drops |x| < r and |y| < r (ego-body returns and no-returns), as the devkit does."""
    near = (np.abs(points[:, 0]) < radius) & (np.abs(points[:, 1]) < radius)
    return points[~near]


def transform(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Applies a 4x4 rigid transform to the xyz of points (N, >=3); other columns are kept."""
    out = points.astype(np.float64, copy=True)
    out[:, :3] = points[:, :3].astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
    return out.astype(points.dtype)


@nb.njit(cache=True, nogil=True)
def _prepare_sweep(raw, matrix, dt, radius, out):
    """One pass over a sweep's points (N, 5): drops non-finite points and those near the sensor
    (|x| < r and |y| < r in the sweep's own frame), moves the rest to the keyframe frame (float64
    arithmetic, as :func:`transform`) and writes dt in the last column. Returns the count kept
    and the count of non-finite points."""
    kept, bad = 0, 0
    for i in range(raw.shape[0]):
        finite = True
        for c in range(raw.shape[1]):
            if not np.isfinite(raw[i, c]):
                finite = False
        if not finite:
            bad += 1
            continue
        x, y, z = np.float64(raw[i, 0]), np.float64(raw[i, 1]), np.float64(raw[i, 2])
        if abs(raw[i, 0]) < radius and abs(raw[i, 1]) < radius:
            continue
        for r in range(3):
            out[kept, r] = matrix[r, 0] * x + matrix[r, 1] * y + matrix[r, 2] * z + matrix[r, 3]
        out[kept, 3] = raw[i, 3]
        out[kept, 4] = dt
        kept += 1
    return kept, bad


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


@dataclass(frozen=True)
class SampleSweeps:
    """The sweeps of one sample in the keyframe lidar frame, keyframe first."""

    points: list[np.ndarray]  # per sweep (N_s, 5) float32, SAMPLE_COLUMNS
    origins: np.ndarray  # (S, 3) float64: each sweep's sensor position
    dts: np.ndarray  # (S,) float64, s: t_keyframe - t_sweep
    dropped: int = 0  # non-finite points dropped while reading
    # all sweeps' points in one array, when ``points`` are its consecutive parts (as
    # load_sample_sweeps reads them): merged() is then this array, not a copy
    packed: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)

    def merged(self) -> np.ndarray:
        """(N, 5) all sweeps' points, SAMPLE_COLUMNS (read-only when it is ``packed``)."""
        if self.packed is not None:
            return self.packed
        return np.concatenate(self.points) if self.points else np.zeros((0, len(SAMPLE_COLUMNS)), np.float32)

    def network_points(self, keep: list[np.ndarray] | None = None, extra: np.ndarray | None = None) -> np.ndarray:
        """(N, 4) float32 x, y, z, dt: what the detector reads, keyframe first; of sweep s only the
        points keep[s] marks (all when keep is None), then the rows of extra ((M, 5), SAMPLE_COLUMNS).
        One pass into one array, not three copies (a merge, a column pick and a cast)."""
        if keep is not None and len(keep) != len(self.points):
            raise ValueError(f"{len(keep)} keep masks for {len(self.points)} sweeps")
        parts = list(zip(self.points, keep or [None] * len(self.points), strict=True))
        if extra is not None:
            parts.append((extra, None))
        parts = [(np.ascontiguousarray(p, np.float32),
                  np.ones(len(p), np.bool_) if k is None else np.ascontiguousarray(k, np.bool_)) for p, k in parts]
        for p, k in parts:
            if p.ndim != 2 or p.shape[1] != len(SAMPLE_COLUMNS) or k.shape != (len(p),):
                raise ValueError(f"points {p.shape} and keep mask {k.shape}: need (N, {len(SAMPLE_COLUMNS)}) and (N,)")
        out = np.empty((sum(int(np.count_nonzero(k)) for _, k in parts), len(NETWORK_COLUMNS)), np.float32)
        row = 0
        for p, k in parts:
            row = _network_rows(p, k, out, row)
        return out


@nb.njit(cache=True, nogil=True)
def _network_rows(points, keep, out, row):
    """Writes x, y, z, dt of the points (N, 5) that keep marks into out from row on; returns the
    next row."""
    for i in range(points.shape[0]):
        if keep[i]:
            out[row, 0] = points[i, X]
            out[row, 1] = points[i, Y]
            out[row, 2] = points[i, Z]
            out[row, 3] = points[i, DT]
            row += 1
    return row


def load_sample_sweeps(files: list[str], transforms: np.ndarray, dts: np.ndarray, near_radius: float
                       ) -> SampleSweeps:
    """Reads the sweeps of one sample, each with its sweep -> keyframe transform and time lag.

    Points near the sensor are dropped in the sweep's own frame, non-finite ones everywhere (and
    counted). The sweeps are consecutive parts of one array (``packed``), so the merged cloud costs
    no copy.
    """
    raws = [load_sweep(path) for path in files]
    # the ring index is not used downstream; the time lag takes its column
    out = np.empty((sum(len(raw) for raw in raws), len(SAMPLE_COLUMNS)), np.float32)
    sweeps, origins, dropped, row = [], [], 0, 0
    for raw, matrix, dt in zip(raws, transforms, dts, strict=True):
        kept, bad = _prepare_sweep(raw, np.ascontiguousarray(matrix, np.float64), float(dt), float(near_radius),
                                   out[row:row + len(raw)])
        dropped += bad
        sweeps.append(out[row:row + kept])
        origins.append(matrix[:3, 3])
        row += kept
    packed = out[:row]
    packed.flags.writeable = False  # merged() hands it out: no caller may change the sweeps through it
    return SampleSweeps(sweeps, np.asarray(origins, dtype=np.float64).reshape(-1, 3),
                        np.asarray(dts, np.float64).reshape(-1), dropped, packed)


def read_sample(index: SampleIndex, i: int, dataroot: str | Path, near_radius: float,
                n: int | None = None) -> SampleSweeps:
    """Sample i of an index: its keyframe and up to n - 1 previous sweeps (default all it has)."""
    n = int(index.sweep_count[i]) if n is None else min(n, int(index.sweep_count[i]))
    files = [str(Path(dataroot) / as_text(p)) for p in index.sweep_path[i, :n]]
    return load_sample_sweeps(files, index.sweep_transform[i, :n], index.sweep_dt[i, :n], near_radius)
