"""Each loss against a hand computation."""

from __future__ import annotations

import math

import pytest
import torch
from wysiwyg.model.anchors import IGNORE, NEGATIVE
from wysiwyg.model.losses import LossWeights, detection_loss, sigmoid_focal, sin_difference, smooth_l1


def test_focal_by_hand() -> None:
    x = torch.tensor([0.0, 2.0])
    t = torch.tensor([1.0, 0.0])
    got = sigmoid_focal(x, t, 0.25, 2.0)
    p1, p2 = 0.5, 1 / (1 + math.exp(-2.0))
    expected = [0.25 * (1 - p1) ** 2 * -math.log(p1), 0.75 * p2**2 * -math.log(1 - p2)]
    torch.testing.assert_close(got, torch.tensor(expected))


def test_smooth_l1_by_hand() -> None:
    beta = 1 / 9
    got = smooth_l1(torch.tensor([0.05, -0.05, 1.0]), 3.0)
    torch.testing.assert_close(got, torch.tensor([0.5 * 0.05**2 / beta, 0.5 * 0.05**2 / beta, 1.0 - 0.5 * beta]))


def test_sin_difference_is_sin_of_the_difference() -> None:
    pred = torch.zeros(1, 9)
    target = torch.zeros(1, 9)
    pred[0, 6], target[0, 6] = 0.9, 0.2
    p, t = sin_difference(pred, target)
    assert float(p[0, 6] - t[0, 6]) == pytest.approx(math.sin(0.7), abs=1e-6)
    turned, t2 = sin_difference(pred + torch.tensor([0, 0, 0, 0, 0, 0, math.pi, 0, 0]), target)
    # a box turned by pi gives the opposite sign: the direction classifier tells the two apart
    assert float(turned[0, 6] - t2[0, 6]) == pytest.approx(math.sin(0.7 + math.pi), abs=1e-6)


def test_detection_loss_by_hand() -> None:
    labels = torch.tensor([[1, NEGATIVE, IGNORE]])
    cls = torch.tensor([[0.0, 0.0, 5.0]])
    box = torch.zeros(1, 3, 9)
    box[0, 0, 0] = 1.0  # dx off by 1 on the positive anchor
    box[0, 0, 7] = 2.0  # vx off by 2
    codes = torch.zeros(1, 3, 9)
    dirs = torch.zeros(1, 3, 2)
    direction = torch.zeros(1, 3, dtype=torch.long)
    out = detection_loss(cls, box, dirs, labels, codes, direction)
    w = LossWeights()
    focal_pos = 0.25 * 0.25 * math.log(2)
    focal_neg = 0.75 * 0.25 * math.log(2)  # the ignored anchor does not count
    assert float(out.cls) == pytest.approx(focal_pos + focal_neg, rel=1e-6)
    beta = 1 / 9
    assert float(out.loc) == pytest.approx((1 - 0.5 * beta) + 0.2 * (2 - 0.5 * beta), rel=1e-6)
    assert float(out.dir) == pytest.approx(math.log(2), rel=1e-6)
    assert float(out.total) == pytest.approx(w.cls * float(out.cls) + w.loc * float(out.loc) + w.dir * float(out.dir))


def test_no_positives_normalises_by_one() -> None:
    labels = torch.tensor([[NEGATIVE, NEGATIVE]])
    out = detection_loss(torch.zeros(1, 2), torch.zeros(1, 2, 9), torch.zeros(1, 2, 2), labels, torch.zeros(1, 2, 9),
                         torch.zeros(1, 2, dtype=torch.long))
    assert float(out.loc) == 0.0 and float(out.cls) == pytest.approx(2 * 0.75 * 0.25 * math.log(2))
