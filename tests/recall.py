"""Recall of an overfit run on its own samples: the share of well-seen ground-truth boxes with a
detection of their class within a distance (the overfit tests of both heads)."""

from __future__ import annotations

import numpy as np


def recall_at(detections, batch, dataset, radius: float = 1.0, min_score: float = 0.3,
              half_range: float = 15.0, min_points: int = 10) -> tuple[int, int]:
    """(found, total) over the boxes centred within +-half_range m with at least min_points points."""
    found = total = 0
    for b, det in enumerate(detections):
        gt, labels = batch.boxes[b], batch.labels[b]
        points = dataset.index.boxes(int(dataset.samples[b])).num_points
        visible = (np.abs(gt[:, :2]) < half_range).all(axis=1) & (points >= min_points)
        for box, label in zip(gt[visible], labels[visible], strict=True):
            mine = (det.labels == label) & (det.scores > min_score)
            total += 1
            found += bool(mine.any() and np.hypot(*(det.boxes[mine, :2] - box[:2]).T).min() < radius)
    return found, total
