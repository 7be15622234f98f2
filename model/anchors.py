"""Anchors per class (SPEC section 5) and their assignment to ground-truth boxes.

Matching uses the nearest-BEV IoU (yaw snapped to 0 or 90 deg), except for traffic cones, which
are matched by centre distance. An anchor is positive when its best IoU reaches the class's match
threshold, or when it is the best anchor of some box; negative below the unmatch threshold;
ignored in between.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from wysiwyg.model.boxes import BoxCoder, nearest_bev_iou
from wysiwyg.pipeline.config import DetectorConfig, Grid

IGNORE, NEGATIVE = -1, 0  # label sentinels; positives are 1 + class index within the head


@dataclass(frozen=True)
class AnchorSpec:
    """Anchors of one class: sizes (w, l, h) in metres, the centre height z, the yaws."""

    name: str
    sizes: tuple[tuple[float, float, float], ...]
    z: float
    yaws: tuple[float, ...]
    match: float  # similarity at or above which an anchor is positive: the IoU, or 1 - d^2 by distance
    unmatch: float  # similarity under which it is negative (ignored in between)
    by_distance: bool = False  # similarity 1 - d^2 of the centres' distance d in metres (the release's)


_BOTH = (0.0, math.pi / 2)
ANCHORS: dict[str, AnchorSpec] = {
    "bus": AnchorSpec("bus", ((2.94, 11.19, 3.47),), -0.07, _BOTH, 0.5, 0.35),
    "car": AnchorSpec("car", ((1.95, 4.61, 1.72),), -0.94, _BOTH, 0.4, 0.3),
    "construction_vehicle": AnchorSpec("construction_vehicle", ((2.73, 6.38, 3.13),), -0.08, _BOTH, 0.4, 0.3),
    "trailer": AnchorSpec("trailer", ((3.0, 15.0, 3.8), (2.0, 3.0, 3.8)), 0.22, _BOTH, 0.5, 0.35),
    "truck": AnchorSpec("truck", ((2.46, 6.74, 2.73),), -0.38, _BOTH, 0.5, 0.35),
    "barrier": AnchorSpec("barrier", ((2.49, 0.49, 0.98),), -1.27, _BOTH, 0.3, 0.2),
    "bicycle": AnchorSpec("bicycle", ((0.60, 1.68, 1.27),), -1.04, _BOTH, 0.3, 0.2),
    "motorcycle": AnchorSpec("motorcycle", ((0.76, 2.10, 1.44),), -0.99, _BOTH, 0.3, 0.2),
    "pedestrian": AnchorSpec("pedestrian", ((0.66, 0.73, 1.76),), -0.74, (0.0,), 0.2, 0.1),
    # positive within sqrt(0.5) = 0.71 m, ignored to sqrt(0.65) = 0.81 m
    "traffic_cone": AnchorSpec("traffic_cone", ((0.40, 0.40, 1.06),), -1.28, (0.0,), 0.5, 0.35, by_distance=True),
}
LARGE_HEAD = ("car", "truck", "trailer", "bus", "construction_vehicle")
SMALL_HEAD = ("pedestrian", "traffic_cone", "bicycle", "motorcycle", "barrier")


def anchors_per_cell(classes: tuple[str, ...]) -> tuple[Tensor, Tensor]:
    """(A, 6) anchor w, l, h, z, yaw, class-in-head and the class index (A,) of each."""
    rows, owner = [], []
    for c, name in enumerate(classes):
        spec = ANCHORS[name]
        for w, l, h in spec.sizes:
            for yaw in spec.yaws:
                rows.append([w, l, h, spec.z, yaw])
                owner.append(c)
    return torch.tensor(rows, dtype=torch.float32), torch.tensor(owner, dtype=torch.long)


def anchor_grid(classes: tuple[str, ...], x_range: tuple[float, float], y_range: tuple[float, float],
                shape: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Anchors at the cell centres of an (H, W) map over x_range, y_range.

    Returns anchors (H * W * A, 7) in the order (row y, column x, anchor) and their class (H * W * A,).
    """
    h, w = shape
    xs = x_range[0] + (torch.arange(w, dtype=torch.float32) + 0.5) * (x_range[1] - x_range[0]) / w
    ys = y_range[0] + (torch.arange(h, dtype=torch.float32) + 0.5) * (y_range[1] - y_range[0]) / h
    per_cell, owner = anchors_per_cell(classes)
    a = per_cell.shape[0]
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    centres = torch.stack([xx, yy], dim=-1)[:, :, None, :].expand(h, w, a, 2)
    dims = per_cell[None, None].expand(h, w, a, 5)
    # (H, W, A, 7): x, y, z, w, l, h, yaw
    anchors = torch.cat([centres, dims[..., 3:4], dims[..., 0:3], dims[..., 4:5]], dim=-1)
    return anchors.reshape(-1, 7), owner.repeat(h * w)


@dataclass(frozen=True)
class Targets:
    """Per anchor: label (IGNORE, NEGATIVE or 1 + class in head), box codes, direction bin, weight."""

    labels: Tensor  # (A,) long
    codes: Tensor  # (A, 9) float, meaningful where labels > 0
    direction: Tensor  # (A,) long: 1 when the box's yaw points backwards relative to the anchor
    weight: Tensor  # (A,) float: the matched box's loss weight for positives, 1 elsewhere


def assign(anchors: Tensor, anchor_class: Tensor, classes: tuple[str, ...], gt_boxes: Tensor, gt_class: Tensor,
           gt_weight: Tensor | None = None, coder: BoxCoder | None = None) -> Targets:
    """Matches anchors (A, 7) of a head to its ground truth: gt_boxes (G, 9), gt_class (G,) in-head
    indices, gt_weight (G,) each box's loss weight (default 1)."""
    coder = coder or BoxCoder()
    n = anchors.shape[0]
    labels = torch.full((n,), NEGATIVE, dtype=torch.long)
    matched = torch.full((n,), -1, dtype=torch.long)
    for c, name in enumerate(classes):
        spec = ANCHORS[name]
        ai = torch.nonzero(anchor_class == c).squeeze(1)
        gi = torch.nonzero(gt_class == c).squeeze(1)
        if gi.numel() == 0 or ai.numel() == 0:
            continue
        if spec.by_distance:
            similarity = 1.0 - torch.cdist(anchors[ai, :2], gt_boxes[gi, :2]) ** 2  # (a, g)
        else:
            similarity = nearest_bev_iou(anchors[ai], gt_boxes[gi])  # (a, g)
        best, arg = similarity.max(dim=1)
        pos, neg = best >= spec.match, best < spec.unmatch
        reachable = similarity.max(dim=0).values > 0
        # every box keeps its best anchor, whatever the thresholds say (if it overlaps any)
        forced = similarity.argmax(dim=0)[reachable]
        arg[forced] = torch.nonzero(reachable).squeeze(1)
        pos[forced] = True
        cls_labels = torch.where(pos, c + 1, torch.where(neg, NEGATIVE, IGNORE))
        # an anchor owned by this class: its label comes from this class only
        labels[ai] = cls_labels
        matched[ai] = torch.where(pos, gi[arg], -1)
    positive = labels > 0
    codes = torch.zeros((n, 9))
    direction = torch.zeros(n, dtype=torch.long)
    weight = torch.ones(n)
    if positive.any():
        boxes = gt_boxes[matched[positive]]
        codes[positive] = coder.encode(boxes, anchors[positive])
        direction[positive] = direction_bin(boxes[:, 6] - anchors[positive, 6])
        if gt_weight is not None:
            weight[positive] = gt_weight[matched[positive]].float()
    return Targets(labels, codes, direction, weight)


def direction_bin(yaw_difference: Tensor) -> Tensor:
    """1 when the box faces away from the anchor's heading (the sin loss cannot tell), else 0."""
    return (torch.remainder(yaw_difference + math.pi / 2, 2 * math.pi) > math.pi).long()


def small_head_window(grid: Grid, cfg: DetectorConfig) -> tuple[slice, slice, tuple[float, float], tuple[float, float]]:
    """Rows, columns of block 1's map kept for the small head, and the x and y ranges they cover."""
    ny, nx = grid.shape[1] // cfg.layer_strides[0], grid.shape[2] // cfg.layer_strides[0]
    cell_x, cell_y = (grid.x_max - grid.x_min) / nx, (grid.y_max - grid.y_min) / ny
    r = cfg.small_head_range
    cols = slice(max(0, int(round((-r - grid.x_min) / cell_x))), min(nx, int(round((r - grid.x_min) / cell_x))))
    rows = slice(max(0, int(round((-r - grid.y_min) / cell_y))), min(ny, int(round((r - grid.y_min) / cell_y))))
    x_range = (grid.x_min + cols.start * cell_x, grid.x_min + cols.stop * cell_x)
    y_range = (grid.y_min + rows.start * cell_y, grid.y_min + rows.stop * cell_y)
    return rows, cols, x_range, y_range


@dataclass(frozen=True)
class HeadAnchors:
    """Anchors of both heads, in the order of the heads' outputs."""

    large: Tensor  # (A_large, 7)
    large_class: Tensor  # (A_large,) index into LARGE_HEAD
    small: Tensor
    small_class: Tensor


def head_anchors(grid: Grid, cfg: DetectorConfig) -> HeadAnchors:
    """The anchors the network's heads predict for, from the grid and the strides alone."""
    _, ny, nx = grid.shape
    stride = cfg.layer_strides[0] / cfg.upsample_strides[0]  # every block is resampled to this stride
    large, large_class = anchor_grid(LARGE_HEAD, (grid.x_min, grid.x_max), (grid.y_min, grid.y_max),
                                     (int(round(ny / stride)), int(round(nx / stride))))
    rows, cols, x_range, y_range = small_head_window(grid, cfg)
    small, small_class = anchor_grid(SMALL_HEAD, x_range, y_range, (rows.stop - rows.start, cols.stop - cols.start))
    return HeadAnchors(large, large_class, small, small_class)
