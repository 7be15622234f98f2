"""Each loss against a hand computation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from wysiwyg.model.anchors import IGNORE, NEGATIVE
from wysiwyg.model.losses import LossWeights, detection_loss, head_terms, sigmoid_focal, sin_difference, smooth_l1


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


def terms(cls, box, dirs, labels, codes, direction, weight=None, anchor_class=None):
    weight = torch.ones(labels.shape) if weight is None else weight
    anchor_class = torch.zeros(labels.shape[1], dtype=torch.long) if anchor_class is None else anchor_class
    return head_terms(cls, box, dirs, labels, codes, direction, weight, anchor_class)


def test_detection_loss_by_hand() -> None:
    labels = torch.tensor([[1, NEGATIVE, IGNORE]])
    cls = torch.tensor([[0.0, 0.0, 5.0]])[..., None]
    box = torch.zeros(1, 3, 9)
    box[0, 0, 0] = 1.0  # dx off by 1 on the positive anchor
    box[0, 0, 7] = 2.0  # vx off by 2
    codes = torch.zeros(1, 3, 9)
    dirs = torch.zeros(1, 3, 2)
    direction = torch.zeros(1, 3, dtype=torch.long)
    out = detection_loss([terms(cls, box, dirs, labels, codes, direction)])
    w = LossWeights()
    focal_pos = 0.25 * 0.25 * math.log(2)
    focal_neg = 0.75 * 0.25 * math.log(2)  # the ignored anchor does not count
    assert float(out.cls) == pytest.approx(focal_pos + focal_neg, rel=1e-6)
    beta = 1 / 9
    assert float(out.loc) == pytest.approx((1 - 0.5 * beta) + 0.2 * (2 - 0.5 * beta), rel=1e-6)
    assert float(out.dir) == pytest.approx(math.log(2), rel=1e-6)
    assert float(out.total) == pytest.approx(w.cls * float(out.cls) + w.loc * float(out.loc) + w.dir * float(out.dir))
    # without velocity codes (the release regresses none) the loc term has no velocity part
    seven = detection_loss([terms(cls, box[..., :7], dirs, labels, codes, direction)])
    assert float(seven.loc) == pytest.approx(1 - 0.5 * beta, rel=1e-6)


def test_no_positives_normalises_by_one() -> None:
    labels = torch.tensor([[NEGATIVE, NEGATIVE]])
    out = detection_loss([terms(torch.zeros(1, 2, 1), torch.zeros(1, 2, 9), torch.zeros(1, 2, 2), labels,
                                torch.zeros(1, 2, 9), torch.zeros(1, 2, dtype=torch.long))])
    assert float(out.loc) == 0.0 and float(out.cls) == pytest.approx(2 * 0.75 * 0.25 * math.log(2))


def _random_head(rng: torch.Generator, b: int, a: int, c: int):
    labels = torch.randint(-1, 3, (b, a), generator=rng)
    return (torch.randn(b, a, c, generator=rng), torch.randn(b, a, 9, generator=rng),
            torch.randn(b, a, 2, generator=rng), labels, torch.randn(b, a, 9, generator=rng),
            torch.randint(0, 2, (b, a), generator=rng),
            torch.where(labels > 0, torch.where(torch.rand(b, a, generator=rng) < 0.3, 0.5, 1.0), 1.0),
            torch.randint(0, c, (a,), generator=rng))


def test_a_batch_loss_is_the_mean_of_its_samples_losses_over_both_heads() -> None:
    """The release's normalisation: per sample by its positives over both heads, then the batch mean."""
    rng = torch.Generator().manual_seed(0)
    large, small = _random_head(rng, 3, 40, 10), _random_head(rng, 3, 25, 10)
    whole = detection_loss([terms(*large), terms(*small)])
    singles = []
    for b in range(3):
        one = [tuple(t[b:b + 1] if t.ndim > 1 else t for t in head) for head in (large, small)]
        singles.append(detection_loss([terms(*one[0]), terms(*one[1])]))
    for field in ("total", "cls", "loc", "dir"):
        assert float(getattr(whole, field)) == pytest.approx(np.mean([float(getattr(s, field)) for s in singles]),
                                                             rel=1e-5)
    # the normaliser counts both heads' positives: one positive off by 1 in dx in the large head, three
    # exact ones in the small head: loc = (1 - beta / 2) / 4 (by its own head's positives it would be / 1)
    large_box = torch.zeros(1, 1, 9)
    large_box[0, 0, 0] = 1.0
    zeros = torch.zeros(1, 3, 9)
    no_dir = torch.zeros(1, 3, dtype=torch.long)
    out = detection_loss([terms(torch.zeros(1, 1, 1), large_box, torch.zeros(1, 1, 2), torch.tensor([[1]]),
                                torch.zeros(1, 1, 9), no_dir[:, :1]),
                          terms(torch.zeros(1, 3, 1), zeros, torch.zeros(1, 3, 2), torch.tensor([[1, 1, 1]]), zeros,
                                no_dir)])
    assert float(out.loc) == pytest.approx((1 - 0.5 / 9) / 4, rel=1e-6)


def test_pasted_objects_weigh_half_and_every_class_logit_learns() -> None:
    labels = torch.tensor([[1, 1]])
    box = torch.zeros(1, 2, 9)
    box[0, :, 0] = 1.0
    codes, dirs = torch.zeros(1, 2, 9), torch.zeros(1, 2, 2)
    direction = torch.zeros(1, 2, dtype=torch.long)
    full = detection_loss([terms(torch.zeros(1, 2, 1), box, dirs, labels, codes, direction)])
    half = detection_loss([terms(torch.zeros(1, 2, 1), box, dirs, labels, codes, direction,
                                 weight=torch.tensor([[1.0, 0.5]]))])
    assert float(half.loc) == pytest.approx(0.75 * float(full.loc))  # (1 + 0.5) / 2 positives
    # ten logits: the anchor's own class is the positive target, the other nine negatives
    ten = detection_loss([terms(torch.zeros(1, 2, 10), box, dirs, labels, codes, direction,
                                anchor_class=torch.tensor([3, 7]))])
    focal_pos, focal_neg = 0.25 * 0.25 * math.log(2), 0.75 * 0.25 * math.log(2)
    assert float(ten.cls) == pytest.approx((2 * focal_pos + 18 * focal_neg) / 2, rel=1e-6)
