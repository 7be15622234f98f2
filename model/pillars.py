"""Pillars: the points of a batch grouped by the grid's x-y cells, with their per-point features.

A point's cell is the grid's own index rule (:meth:`~wysiwyg.pipeline.config.Grid.voxel_index`),
the same the raycasting kernels use, so a point's pillar lies over the voxel its ray ends in.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor
from wysiwyg.pipeline.config import Grid

POINT_FEATURES = 8  # r, z, dt, offsets to the pillar's point mean x y z, offsets to the pillar centre x y


@dataclass(frozen=True)
class Pillars:
    """A batch of pillars: per-point features, validity, and where each pillar goes."""

    features: Tensor  # (P, M, 8)
    mask: Tensor  # (P, M) bool: real points
    coords: Tensor  # (P, 3) long: batch, row (y), column (x)

    def to(self, device: torch.device) -> Pillars:
        return replace(self, features=self.features.to(device), mask=self.mask.to(device),
                       coords=self.coords.to(device))


def pillarize(points: np.ndarray, grid: Grid, max_points: int, max_pillars: int,
              rng: np.random.Generator) -> Pillars:
    """Groups points (N, 5: batch, x, y, z, dt) into pillars of the grid's x-y cells.

    Points whose voxel lies outside the grid are dropped; a pillar keeps a random max_points of
    its points and a sample keeps a random max_pillars of its pillars (the resampling is seeded).
    """
    nz, ny, nx = grid.shape
    voxel = grid.voxel_index(points[:, 1:4])
    inside = np.all((voxel >= 0) & (voxel < grid.dims_xyz), axis=1)
    pts = points[inside]
    ix, iy = voxel[inside, 0], voxel[inside, 1]
    batch = pts[:, 0].astype(np.int64)
    key = (batch * ny + iy) * nx + ix
    shuffled = rng.permutation(len(key))  # a stable sort of shuffled points: random order within pillars
    order = shuffled[np.argsort(key[shuffled], kind="stable")]
    key, pts = key[order], pts[order]
    uniq, start, inverse = np.unique(key, return_index=True, return_inverse=True)
    # pillars kept: all, or a random max_pillars of each sample's
    sample_of = uniq // (ny * nx)
    keep = np.ones(len(uniq), bool)
    for b in np.unique(sample_of):
        mine = np.flatnonzero(sample_of == b)
        if len(mine) > max_pillars:
            keep[mine] = False
            keep[rng.choice(mine, max_pillars, replace=False)] = True
    row_of = np.cumsum(keep) - 1  # pillar -> row in the output
    rank = np.arange(len(key)) - start[inverse]  # position of each point within its pillar
    use = keep[inverse] & (rank < max_points)
    p = int(keep.sum())
    rows, slots, chunk = row_of[inverse[use]], rank[use], pts[use]
    counts = np.bincount(rows, minlength=p).astype(np.float64)
    sums = np.stack([np.bincount(rows, chunk[:, c], minlength=p) for c in (1, 2, 3)], 1)
    mean = sums / np.maximum(counts, 1)[:, None]
    k = uniq[keep]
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
