"""Reading a sample's sweeps: the one-pass kernel against the obvious numpy steps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from wysiwyg.pipeline.sweeps import DT, NETWORK_COLUMNS, SampleSweeps, drop_near_sensor, load_sample_sweeps, transform


def reference(raw: np.ndarray, matrix: np.ndarray, dt: float, radius: float) -> tuple[np.ndarray, int]:
    """Drop the non-finite points, then those near the sensor, move the rest, write dt."""
    finite = np.isfinite(raw).all(axis=1)
    points = drop_near_sensor(raw[finite], radius)
    moved = transform(points, matrix)
    moved[:, DT] = dt
    return moved, int((~finite).sum())


def rigid(yaw: float, pitch: float, t: np.ndarray) -> np.ndarray:
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    m = np.eye(4)
    m[:3, :3] = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    m[:3, 3] = t
    return m


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(-3.2, 3.2), st.floats(-0.05, 0.05), st.floats(0.0, 2.0))
def test_the_sweep_kernel_equals_the_numpy_steps(tmp_path_factory, seed: int, yaw: float, pitch: float,
                                                 radius: float) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 400))
    raw = np.concatenate([rng.normal(0, 8, (n, 3)), rng.uniform(0, 100, (n, 1)), rng.integers(0, 32, (n, 1))],
                         1).astype(np.float32)
    raw[rng.random(n) < 0.2, :2] *= 0.05  # some near the sensor
    bad = rng.random((n, 5)) < 0.02
    raw[bad] = rng.choice(np.array([np.nan, np.inf, -np.inf], np.float32), size=int(bad.sum()))
    path = Path(tmp_path_factory.mktemp("sweep")) / "s.pcd.bin"
    raw.tofile(path)
    if n == 0:
        path.write_bytes(np.zeros(5, np.float32).tobytes())  # one point at the origin: near, dropped
        raw = np.zeros((1, 5), np.float32)
    matrix = rigid(yaw, pitch, rng.normal(0, 3, 3))
    dt = float(rng.uniform(0, 0.5))
    got = load_sample_sweeps([str(path)], matrix[None], np.array([dt]), radius)
    want, dropped = reference(raw, matrix, dt, radius)
    np.testing.assert_array_equal(got.points[0], want)
    assert got.dropped == dropped and got.points[0].dtype == np.float32
    np.testing.assert_array_equal(got.origins[0], matrix[:3, 3])


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans(), st.booleans())
def test_network_points_are_the_kept_rows_merged_in_the_network_columns(seed: int, masked: bool, extra: bool) -> None:
    rng = np.random.default_rng(seed)
    n_sweeps = int(rng.integers(1, 5))
    points = [rng.normal(0, 10, (int(rng.integers(0, 50)), 5)).astype(np.float32) for _ in range(n_sweeps)]
    keep = [rng.random(len(p)) < rng.random() for p in points] if masked else None
    more = rng.normal(0, 10, (int(rng.integers(0, 20)), 5)).astype(np.float32) if extra else None
    sample = SampleSweeps(points, np.zeros((len(points), 3)), np.arange(len(points), dtype=np.float64))
    rows = [p if keep is None else p[k] for p, k in zip(points, keep or points, strict=True)]
    want = np.concatenate(rows + ([more] if extra else []))[:, NETWORK_COLUMNS].astype(np.float32)
    got = sample.network_points(keep, more)
    assert got.dtype == np.float32 and got.flags.c_contiguous
    np.testing.assert_array_equal(got, want)


def test_network_points_refuse_a_keep_mask_of_another_length() -> None:
    sample = SampleSweeps([np.zeros((3, 5), np.float32)], np.zeros((1, 3)), np.zeros(1))
    with pytest.raises(ValueError, match="keep mask"):
        sample.network_points([np.ones(2, bool)])
    with pytest.raises(ValueError, match="2 keep masks for 1 sweeps"):
        sample.network_points([np.ones(3, bool)] * 2)


def test_a_sweep_cut_anywhere_but_between_points_is_refused(tmp_path: Path) -> None:
    """A .pcd.bin cut inside a point, inside a float too (np.fromfile drops a partial float), is
    refused by name; a file of whole points reads as those points."""
    from wysiwyg.pipeline.sweeps import SweepError, load_sweep

    points = np.arange(60, dtype=np.float32).reshape(12, 5)
    whole = points.tobytes()
    path = tmp_path / "cut.pcd.bin"
    for cut in range(len(whole) + 1):
        path.write_bytes(whole[:cut])
        if cut and cut % 20 == 0:
            np.testing.assert_array_equal(load_sweep(path), points[: cut // 20])
        else:
            with pytest.raises(SweepError, match="cut.pcd.bin"):
                load_sweep(path)


def test_a_samples_sweeps_are_parts_of_one_array_that_merged_hands_out_uncopied(tmp_path: Path) -> None:
    """load_sample_sweeps reads the sweeps one after another into one array: merged() is that
    array (read-only, the concatenation of the sweeps), each sweep still its own array; a sample
    built from separate arrays is concatenated."""
    rng = np.random.default_rng(3)
    files, raws = [], []
    for s, n in enumerate((40, 0, 25)):
        raw = np.concatenate([rng.normal(0, 8, (n, 3)), rng.uniform(0, 1, (n, 2))], 1).astype(np.float32)
        raw[:5, :2] *= 0.01  # near the sensor: dropped, so the parts are shorter than the files
        path = tmp_path / f"{s}.pcd.bin"
        (raw if n else np.zeros((1, 5), np.float32)).tofile(path)
        files.append(str(path))
        raws.append(raw)
    matrices = np.stack([rigid(0.1 * s, 0.0, rng.normal(0, 2, 3)) for s in range(3)])
    dts = np.array([0.0, 0.05, 0.1])
    sample = load_sample_sweeps(files, matrices, dts, 1.0)
    merged = sample.merged()
    np.testing.assert_array_equal(merged, np.concatenate(sample.points))
    for raw, matrix, dt, part in zip(raws, matrices, dts, sample.points, strict=True):
        np.testing.assert_array_equal(part, reference(raw, matrix, dt, 1.0)[0] if len(raw) else np.zeros((0, 5)))
        assert part.size == 0 or np.shares_memory(part, merged)
    assert not merged.flags.writeable and sample.points[0].flags.writeable
    loose = SampleSweeps([p.copy() for p in sample.points], sample.origins, sample.dts)
    np.testing.assert_array_equal(loose.merged(), merged)
