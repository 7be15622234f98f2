"""Detection losses (SPEC section 5): sigmoid focal, smooth L1 on the sin difference, direction.

Weights follow the released config: classification 1, localisation 2, direction 0.2 (the paper
text's "classification x 2" is not used), velocity codes weighted 0.2 inside the localisation
term as mmdetection3d does; every term is normalised by the number of positive anchors.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor
from wysiwyg.model.anchors import IGNORE


@dataclass(frozen=True)
class LossWeights:
    cls: float = 1.0
    loc: float = 2.0
    dir: float = 0.2
    velocity: float = 0.2
    alpha: float = 0.25
    gamma: float = 2.0
    sigma: float = 3.0


@dataclass(frozen=True)
class Losses:
    total: Tensor
    cls: Tensor
    loc: Tensor
    dir: Tensor


def sigmoid_focal(logits: Tensor, targets: Tensor, alpha: float, gamma: float) -> Tensor:
    """Element-wise focal loss of logits against 0/1 targets (same shape)."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * (1 - p_t) ** gamma * ce


def smooth_l1(diff: Tensor, sigma: float) -> Tensor:
    """Element-wise smooth L1 with the SECOND parametrisation (beta = 1 / sigma^2)."""
    beta = 1.0 / sigma**2
    a = diff.abs()
    return torch.where(a < beta, 0.5 * a**2 / beta, a - 0.5 * beta)


def sin_difference(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Replaces the yaw codes (index 6) so that their difference is sin(pred - target)."""
    p, t = pred[..., 6], target[..., 6]
    pred = torch.cat([pred[..., :6], (torch.sin(p) * torch.cos(t))[..., None], pred[..., 7:]], dim=-1)
    target = torch.cat([target[..., :6], (torch.cos(p) * torch.sin(t))[..., None], target[..., 7:]], dim=-1)
    return pred, target


def detection_loss(cls: Tensor, box: Tensor, dirs: Tensor, labels: Tensor, codes: Tensor, direction: Tensor,
                   weights: LossWeights | None = None) -> Losses:
    """cls (B, A), box (B, A, 9), dirs (B, A, 2) predictions against labels (B, A), codes (B, A, 9),
    direction (B, A) targets (from :func:`wysiwyg.model.anchors.assign`)."""
    w = weights or LossWeights()
    positive = labels > 0
    n_pos = positive.sum().clamp(min=1).float()
    cared = labels != IGNORE
    cls_loss = (sigmoid_focal(cls, positive.float(), w.alpha, w.gamma) * cared).sum() / n_pos
    code_weights = torch.ones(box.shape[-1], device=box.device)
    code_weights[7:] = w.velocity
    pred, target = sin_difference(box[positive], codes[positive])
    loc_loss = (smooth_l1(pred - target, w.sigma) * code_weights).sum() / n_pos
    dir_loss = F.cross_entropy(dirs[positive], direction[positive], reduction="sum") / n_pos
    total = w.cls * cls_loss + w.loc * loc_loss + w.dir * dir_loss
    return Losses(total, cls_loss, loc_loss, dir_loss)
