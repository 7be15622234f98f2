"""Slow, obviously-correct references for the collate's kernels (numpy and torch, whole arrays).

- :func:`pillarize_reference`: pillars by a stable sort of the points' cell keys and bincounts.
- :func:`assign_reference`: anchor targets from the dense (anchors, boxes) similarity matrices.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor
from wysiwyg.model.anchors import ANCHORS, IGNORE, NEGATIVE, Targets, direction_bin
from wysiwyg.model.boxes import BoxCoder, nearest_bev_iou
from wysiwyg.model.pillars import POINT_FEATURES, Pillars
from wysiwyg.pipeline.config import Grid


def pillarize_reference(points: np.ndarray, grid: Grid, max_points: int, max_pillars: int) -> Pillars:
    """:func:`wysiwyg.model.pillars.pillarize` with numpy's sorts and bincounts: points (N, 5:
    batch, x, y, z, dt) grouped into pillars of the grid's x-y cells.

    Filled in point order, as the release's voxel generator: a pillar keeps its first max_points
    points, and a sample its first max_pillars pillars (in the order of their first points), so
    with points ordered keyframe first, then older sweeps, then pasted points, the keyframe is
    kept whole. Points whose voxel lies outside the grid are dropped. The pillars come out in the
    order of their first points.
    """
    nz, ny, nx = grid.shape
    voxel = grid.voxel_index(points[:, 1:4])
    inside = np.all((voxel >= 0) & (voxel < grid.dims_xyz), axis=1)
    pts = points[inside]
    ix, iy = voxel[inside, 0], voxel[inside, 1]
    batch = pts[:, 0].astype(np.int64)
    key = (batch * ny + iy) * nx + ix
    order = np.argsort(key, kind="stable")  # grouped by pillar, in point order within each
    key, pts = key[order], pts[order]
    uniq, start, inverse = np.unique(key, return_index=True, return_inverse=True)
    # each sample keeps the first max_pillars of its pillars, ranked by their first point
    by_first = np.lexsort((order[start], uniq // (ny * nx)))  # by sample, then by first point
    sample_of = uniq[by_first] // (ny * nx)
    rank = np.arange(len(uniq)) - np.searchsorted(sample_of, sample_of, side="left")
    kept_in_order = by_first[rank < max_pillars]
    keep = np.zeros(len(uniq), bool)
    keep[kept_in_order] = True
    row_of = np.full(len(uniq), -1, np.int64)  # pillar -> output row
    row_of[kept_in_order] = np.arange(len(kept_in_order))
    slot = np.arange(len(key)) - start[inverse]  # position of each point within its pillar
    use = keep[inverse] & (slot < max_points)
    p = len(kept_in_order)
    rows, slots, chunk = row_of[inverse[use]], slot[use], pts[use]
    counts = np.bincount(rows, minlength=p).astype(np.float64)
    sums = np.stack([np.bincount(rows, chunk[:, c], minlength=p) for c in (1, 2, 3)], 1)
    mean = sums / np.maximum(counts, 1)[:, None]
    k = uniq[kept_in_order]
    cy, cx = (k // nx) % ny, k % nx
    centre_x = grid.x_min + (cx + 0.5) * grid.voxel
    centre_y = grid.y_min + (cy + 0.5) * grid.voxel
    feats = np.zeros((p, max_points, POINT_FEATURES), np.float32)
    mask = np.zeros((p, max_points), bool)
    feats[rows, slots, 0] = np.hypot(chunk[:, 1], chunk[:, 2])
    feats[rows, slots, 1] = chunk[:, 3]
    feats[rows, slots, 2] = chunk[:, 4]
    feats[rows, slots, 3:6] = chunk[:, 1:4] - mean[rows]
    feats[rows, slots, 6] = chunk[:, 1] - centre_x[rows]
    feats[rows, slots, 7] = chunk[:, 2] - centre_y[rows]
    mask[rows, slots] = True
    coords = np.stack([k // (ny * nx), cy, cx], 1).astype(np.int64)
    return Pillars(torch.from_numpy(feats), torch.from_numpy(mask), torch.from_numpy(coords))


def assign_reference(anchors: Tensor, anchor_class: Tensor, classes: tuple[str, ...], gt_boxes: Tensor,
                     gt_class: Tensor, gt_weight: Tensor | None = None, coder: BoxCoder | None = None) -> Targets:
    """:func:`wysiwyg.model.anchors.assign` on the dense (anchors, boxes) similarity matrix of
    each class, reduced by torch's max and argmax."""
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
            d = anchors[ai, None, :2].double() - gt_boxes[None, gi, :2].double()
            similarity = 1.0 - (d**2).sum(-1)  # (a, g)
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
