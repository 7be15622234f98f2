"""The object crop kernel (`objects._in_moving_boxes`, the runs of BEV bins each footprint crosses)
against the obvious reference: each box's mask over every point (`points_in_box`), in point order."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from wysiwyg.pipeline.objects import _in_moving_boxes, points_in_box


def crop(points: np.ndarray, starts: np.ndarray, dts: np.ndarray, boxes: np.ndarray,
         velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The kernel's CSR (ptr, idx), its rows checked against the points it names."""
    ptr, idx, rows = _in_moving_boxes(points, starts, dts, boxes, velocity)
    assert rows.dtype == np.float32 and rows.shape == (len(idx), points.shape[1])
    np.testing.assert_array_equal(rows, points[idx])
    return ptr, idx


def _in_boxes(points: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The kernel on boxes standing still, the points one sweep."""
    return crop(points, np.array([0, len(points)]), np.zeros(1), boxes, np.zeros((len(boxes), 2)))


def reference(points: np.ndarray, boxes: np.ndarray) -> list[np.ndarray]:
    return [np.flatnonzero(points_in_box(points, b)) for b in boxes]


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 3000), k=st.integers(0, 30),
       spread=st.sampled_from([3.0, 30.0, 300.0]), on_edges=st.booleans())
def test_the_binned_crop_equals_every_box_against_every_point(seed: int, n: int, k: int, spread: float,
                                                               on_edges: bool) -> None:
    rng = np.random.default_rng(seed)
    boxes = np.column_stack([rng.uniform(-spread, spread, (k, 2)), rng.uniform(-2, 1, k),
                             rng.uniform(0.3, 3.0, k), rng.uniform(0.3, 16.0, k), rng.uniform(0.5, 4.0, k),
                             rng.uniform(-np.pi, np.pi, k)])
    # points around the boxes and anywhere, some on the boxes' faces and on the bins' edges
    near = boxes[rng.integers(0, k, n)] if k else np.zeros((n, 7))
    points = np.column_stack([near[:, :3] + rng.normal(0, 2.0, (n, 3)), rng.uniform(0, 1, (n, 2))])
    points[: n // 4, :2] = rng.uniform(-2 * spread, 2 * spread, (n // 4, 2))
    if on_edges and k and n:
        j = rng.integers(0, k, n // 3)
        c, s = np.cos(boxes[j, 6]), np.sin(boxes[j, 6])
        half_l = boxes[j, 4] / 2
        points[: n // 3, 0] = boxes[j, 0] + c * half_l
        points[: n // 3, 1] = boxes[j, 1] + s * half_l
        # the footprint's corners: the ends of the runs of bins the crop lists per row
        corner = j[: n // 6]
        sign = rng.choice([-1.0, 1.0], (len(corner), 2))
        half_w = boxes[corner, 3] / 2
        points[: len(corner), 0] = boxes[corner, 0] + sign[:, 0] * c[: len(corner)] * half_l[: len(corner)] \
            - sign[:, 1] * s[: len(corner)] * half_w
        points[: len(corner), 1] = boxes[corner, 1] + sign[:, 0] * s[: len(corner)] * half_l[: len(corner)] \
            + sign[:, 1] * c[: len(corner)] * half_w
        points[n // 3: n // 2, :2] = np.round(points[n // 3: n // 2, :2])  # whole metres: the bins' edges
    points = points.astype(np.float32)
    ptr, idx = _in_boxes(points, boxes)
    want = reference(points, boxes)
    assert len(ptr) == k + 1
    for j in range(k):
        np.testing.assert_array_equal(idx[ptr[j]:ptr[j + 1]], want[j])


def test_a_box_far_from_the_others_and_no_points() -> None:
    boxes = np.array([[0, 0, 0, 2, 4, 2, 0.3], [5000, -5000, 0, 2, 4, 2, 1.0]])
    points = np.array([[0.1, 0.2, 0.0, 0, 0], [5000.5, -5000.2, 0.1, 0, 0], [2500, 0, 0, 0, 0]], np.float32)
    ptr, idx = _in_boxes(points, boxes)
    assert idx[ptr[0]:ptr[1]].tolist() == [0] and idx[ptr[1]:ptr[2]].tolist() == [1]
    ptr, idx = _in_boxes(points[:0], boxes)
    assert ptr.tolist() == [0, 0, 0] and idx.size == 0


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), sizes=st.lists(st.integers(0, 400), min_size=1, max_size=11),
       k=st.integers(0, 12))
def test_moving_boxes_crop_each_sweep_where_the_box_stood(seed: int, sizes: list[int], k: int) -> None:
    rng = np.random.default_rng(seed)
    boxes = np.column_stack([rng.uniform(-20, 20, (k, 2)), rng.uniform(-2, 1, k), rng.uniform(0.5, 3.0, k),
                             rng.uniform(0.5, 12.0, k), rng.uniform(0.5, 4.0, k), rng.uniform(-np.pi, np.pi, k)])
    velocity = rng.uniform(-15, 15, (k, 2)) * (rng.random((k, 1)) < 0.6)  # some standing still
    dts = np.sort(rng.uniform(0, 0.5, len(sizes)))
    starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    n = int(starts[-1])
    near = boxes[rng.integers(0, k, n)] if k else np.zeros((n, 7))
    points = np.column_stack([near[:, :3] + rng.normal(0, 2.5, (n, 3)), np.zeros((n, 2))]).astype(np.float32)
    ptr, idx = crop(points, starts, dts, boxes, velocity)
    for j in range(k):
        want = []
        for g in range(len(sizes)):
            moved = boxes[j].copy()
            moved[:2] -= velocity[j] * dts[g]
            want.append(starts[g] + np.flatnonzero(points_in_box(points[starts[g]:starts[g + 1]], moved)))
        np.testing.assert_array_equal(idx[ptr[j]:ptr[j + 1]], np.concatenate(want))
