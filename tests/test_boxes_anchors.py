"""Box coding, nearest-BEV IoU, NMS, anchors and target assignment, by hand and against brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from wysiwyg.model.anchors import ANCHORS, IGNORE, NEGATIVE, anchor_grid, anchors_per_cell, assign, direction_bin
from wysiwyg.model.boxes import BoxCoder, bev_corners, bev_overlaps, nearest_bev, nearest_bev_iou, nms


def test_coder_round_trip_and_hand_values() -> None:
    anchor = torch.tensor([[0.0, 0.0, -1.0, 2.0, 4.0, 1.5, 0.0]])
    box = torch.tensor([[1.0, 2.0, -0.5, 2.2, 4.4, 1.8, 0.3, 3.0, -1.0]])
    code = BoxCoder().encode(box, anchor)
    diag = math.sqrt(20)
    expected = [1 / diag, 2 / diag, 0.5 / 1.5, math.log(1.1), math.log(1.1), math.log(1.2), 0.3, 3.0, -1.0]
    np.testing.assert_allclose(code[0].numpy(), expected, rtol=1e-6)
    torch.testing.assert_close(BoxCoder().decode(code, anchor), box)


def test_nearest_bev_snaps_yaw() -> None:
    box = torch.tensor([[0.0, 0.0, 0.0, 2.0, 4.0, 1.0, math.pi / 2 - 0.1]])  # nearly 90 deg: l along y
    np.testing.assert_allclose(nearest_bev(box)[0].numpy(), [-1, -2, 1, 2])
    box[0, 6] = 0.2
    np.testing.assert_allclose(nearest_bev(box)[0].numpy(), [-2, -1, 2, 1])


def test_iou_by_hand() -> None:
    a = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0]])
    b = torch.tensor([[1.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0], [5.0, 5.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    np.testing.assert_allclose(nearest_bev_iou(a, b)[0].numpy(), [2 / 6, 0.0], rtol=1e-6)


def _brute_nms(boxes: np.ndarray, scores: np.ndarray, thr: float) -> list[int]:
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    kept: list[int] = []
    for i in order:
        ok = True
        for j in kept:
            iou = float(nearest_bev_iou(torch.tensor(boxes[[i]]), torch.tensor(boxes[[j]]))[0, 0])
            if iou > thr:
                ok = False
                break
        if ok:
            kept.append(i)
    return kept


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 30), st.sampled_from([0.1, 0.2, 0.5]))
def test_nms_equals_brute_force(seed: int, n: int, thr: float) -> None:
    rng = np.random.default_rng(seed)
    boxes = np.concatenate([rng.uniform(-5, 5, (n, 3)), rng.uniform(0.5, 4, (n, 3)), rng.uniform(-3, 3, (n, 1))], 1)
    scores = rng.uniform(0, 1, n).round(2)  # ties on purpose
    kept = nms(torch.tensor(boxes, dtype=torch.float32), torch.tensor(scores, dtype=torch.float32), thr)
    assert kept.tolist() == _brute_nms(boxes.astype(np.float32), scores.astype(np.float32), thr)


def test_anchor_table_is_the_spec() -> None:
    assert ANCHORS["car"].sizes == ((1.95, 4.61, 1.72),) and ANCHORS["car"].z == -0.94
    assert (ANCHORS["car"].match, ANCHORS["car"].unmatch) == (0.4, 0.3)
    assert ANCHORS["trailer"].sizes == ((3.0, 15.0, 3.8), (2.0, 3.0, 3.8))
    assert ANCHORS["pedestrian"].yaws == (0.0,) and ANCHORS["traffic_cone"].by_distance
    per_cell, owner = anchors_per_cell(("car", "trailer", "pedestrian"))
    assert per_cell.shape == (2 + 4 + 1, 5) and owner.tolist() == [0, 0, 1, 1, 1, 1, 2]


def test_anchor_grid_centres() -> None:
    anchors, owner = anchor_grid(("car",), (-2.0, 2.0), (-1.0, 1.0), (2, 4))
    assert anchors.shape == (2 * 4 * 2, 7)
    grid = anchors.reshape(2, 4, 2, 7)
    np.testing.assert_allclose(grid[0, 0, 0, :2].numpy(), [-1.5, -0.5])
    np.testing.assert_allclose(grid[1, 3, 1, :2].numpy(), [1.5, 0.5])
    assert grid[1, 3, 1, 6] == pytest.approx(math.pi / 2) and grid[0, 0, 0, 2] == pytest.approx(-0.94)


def test_assignment_by_hand() -> None:
    anchors, owner = anchor_grid(("car", "pedestrian"), (0.0, 8.0), (0.0, 4.0), (2, 4))  # 2 m cells
    car = torch.tensor([[3.0, 1.0, -0.9, 1.95, 4.61, 1.72, 0.05, 2.0, 0.0]])
    ped = torch.tensor([[7.0, 3.0, -0.7, 0.66, 0.73, 1.76, 0.0, 0.0, 0.0]])
    t = assign(anchors, owner, ("car", "pedestrian"), torch.cat([car, ped]), torch.tensor([0, 1]))
    pos = torch.nonzero(t.labels > 0).squeeze(1)
    assert set(t.labels[pos].tolist()) == {1, 2}
    # the yaw-0 car anchors at x = 3 (the box spans 0.7 .. 5.3) match; the yaw-90 ones do not
    car_pos = [i for i in pos.tolist() if t.labels[i] == 1]
    assert car_pos and all(abs(anchors[i, 6]) < 1e-6 for i in car_pos)
    decoded = BoxCoder().decode(t.codes[car_pos], anchors[car_pos])
    torch.testing.assert_close(decoded, car.expand(len(car_pos), 9), atol=1e-5, rtol=1e-5)
    # IoU 0.39 (between unmatch 0.3 and match 0.4): ignored; far away: negative
    assert t.labels[0] == IGNORE and t.labels[(1 * 4 + 3) * 3] == NEGATIVE
    # only the pedestrian anchor on the pedestrian matches (the next one is 2 m away)
    ped_pos = [i for i in pos.tolist() if t.labels[i] == 2]
    assert len(ped_pos) == 1 and anchors[ped_pos[0], :2].tolist() == [7.0, 3.0]


def test_direction_bin() -> None:
    assert direction_bin(torch.tensor([0.0, 0.4, math.pi, -math.pi + 0.1, math.pi / 2 - 0.01])).tolist() == \
        [0, 0, 1, 1, 0]


def _random_boxes(rng: np.random.Generator, n: int, classes: int, spread: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes (n, 9) around the origin and their classes; the last repeats the first, so that ties occur."""
    size = rng.uniform(0.3, 12.0, (n, 3))
    boxes = np.concatenate([rng.uniform(-spread, spread, (n, 2)), rng.uniform(-2, 1, (n, 1)), size,
                            rng.choice([0.0, np.pi / 2, np.pi, 1.0], n)[:, None], rng.normal(0, 1, (n, 2))], 1)
    cls = rng.integers(0, classes, n)
    if n > 1:
        boxes[-1], cls[-1] = boxes[0], cls[0]
    return torch.as_tensor(boxes, dtype=torch.float32), torch.as_tensor(cls)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(0, 25), spread=st.sampled_from([3.0, 20.0, 60.0]),
       head=st.sampled_from(["large", "small"]))
def test_assignment_equals_the_dense_reference(seed: int, n: int, spread: float, head: str) -> None:
    from reference_batch import assign_reference
    from wysiwyg.model.anchors import LARGE_HEAD, SMALL_HEAD, head_anchors
    from wysiwyg.pipeline.config import load_config

    cfg = load_config("tiny")
    anchors = head_anchors(cfg.grid, cfg.detector)
    a, owner, classes = ((anchors.large, anchors.large_class, LARGE_HEAD) if head == "large"
                         else (anchors.small, anchors.small_class, SMALL_HEAD))
    rng = np.random.default_rng(seed)
    boxes, cls = _random_boxes(rng, n, len(classes), spread)
    weight = torch.as_tensor(rng.uniform(0.1, 1.0, n), dtype=torch.float32)
    got = assign(a, owner, classes, boxes, cls, weight)
    want = assign_reference(a, owner, classes, boxes, cls, weight)
    for field in ("labels", "codes", "direction", "weight"):
        assert torch.equal(getattr(got, field), getattr(want, field)), field


def reference_corners(boxes: np.ndarray) -> np.ndarray:
    """The corners by numpy's broadcasting: centre + (+-l/2) along the heading + (+-w/2) across."""
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    along, across = np.stack([c, s], 1), np.stack([-s, c], 1)
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64)
    return (boxes[:, None, :2] + signs[None, :, 0:1] * (boxes[:, 4, None, None] / 2 * along[:, None])
            + signs[None, :, 1:2] * (boxes[:, 3, None, None] / 2 * across[:, None]))


def reference_overlaps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Every pair, every candidate axis (both rectangles' edge directions), by brute force."""
    ca, cb = reference_corners(a), reference_corners(b)
    out = np.zeros((len(a), len(b)), bool)
    for i in range(len(a)):
        for j in range(len(b)):
            axes = [r[k] - r[0] for r in (ca[i], cb[j]) for k in (1, 3)]
            out[i, j] = not any((ca[i] @ ax).max() < (cb[j] @ ax).min() or (cb[j] @ ax).max() < (ca[i] @ ax).min()
                                for ax in axes)
    return out


_box = st.tuples(st.integers(-6, 6), st.integers(-6, 6), st.integers(1, 4), st.integers(1, 6),
                 st.one_of(st.sampled_from([0.0, math.pi / 2, math.pi / 4, -math.pi]), st.floats(-4.0, 4.0)))


@settings(max_examples=300, deadline=None)
@given(st.lists(_box, min_size=0, max_size=6), st.lists(_box, min_size=0, max_size=6))
def test_bev_overlaps_equal_the_brute_force_separating_axis_test(a, b) -> None:
    """Integer centres and sizes with right-angle headings touch exactly (touching overlaps)."""
    def boxes(rows):
        return np.array([[x, y, 0.0, w, length, 1.0, yaw] for x, y, w, length, yaw in rows], np.float64).reshape(-1, 7)
    a, b = boxes(a), boxes(b)
    np.testing.assert_allclose(bev_corners(a), reference_corners(a), rtol=0, atol=1e-12)
    got = bev_overlaps(a, b)
    assert got.shape == (len(a), len(b))
    np.testing.assert_array_equal(got, reference_overlaps(a, b))


def test_touching_rectangles_overlap_and_apart_ones_do_not() -> None:
    unit = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0]])
    moved = unit.copy()
    moved[0, 0] = 2.0  # sharing the edge x = 1
    assert bev_overlaps(unit, moved)[0, 0]
    moved[0, 0] = 2.001
    assert not bev_overlaps(unit, moved)[0, 0]
