"""Augmentation: object sampling from the database, pasting with Alg. 1, random flips.

Every function takes its randomness as an argument (a numpy Generator), so a sample's
augmentation is a function of its seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from wysiwyg.model.boxes import nearest_bev_iou
from wysiwyg.pipeline import raycast
from wysiwyg.pipeline.classes import DETECTION_CLASSES
from wysiwyg.pipeline.config import AugmentConfig, Grid
from wysiwyg.pipeline.objects import ObjectPart, points_in_box

MODES = ("none", "naive", "culling", "drilling")


@dataclass(frozen=True)
class Scene:
    """One training sample in the keyframe lidar frame."""

    sweeps: list[np.ndarray]  # keyframe first, each (N, 5): x, y, z, intensity, dt
    origins: np.ndarray  # (S, 3)
    boxes: np.ndarray  # (K, 9): x, y, z, w, l, h, yaw, vx, vy (velocity NaN -> 0)
    labels: np.ndarray  # (K,) class index


@dataclass(frozen=True)
class Pasted:
    """The result of pasting: the scene's sweeps and the kept pasted points, and the volume."""

    scene: Scene
    counts: raycast.TemporalCounts  # over all sweeps, after Alg. 1
    instantaneous: np.ndarray  # int8, keyframe sweep after Alg. 1
    keep_points: list[np.ndarray]  # per sweep: which original points survive
    keep_pasted: list[np.ndarray]  # per sweep: which pasted points survive


def sample_objects(db: ObjectPart, existing: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator,
                   exclude_sample: int | None = None) -> np.ndarray:
    """Indices of database objects to paste: up to max_per_class of each configured class, at their
    original pose, none overlapping (BEV) an existing box or each other."""
    chosen: list[int] = []
    taken = torch.as_tensor(existing[:, :7], dtype=torch.float32).reshape(-1, 7)
    for name in cfg.classes:
        label = DETECTION_CLASSES.index(name)
        pool = np.flatnonzero((db.label == label) & (db.num_points >= cfg.min_points))
        if exclude_sample is not None:
            pool = pool[db.sample[pool] != exclude_sample]
        if pool.size == 0:
            continue
        for k in rng.permutation(pool)[: cfg.max_per_class * 3]:  # a few tries per slot
            if sum(db.label[c] == label for c in chosen) >= cfg.max_per_class:
                break
            box = torch.as_tensor(db.box[k][None, :7], dtype=torch.float32)
            if taken.shape[0] and float(nearest_bev_iou(box, taken).max()) > 0.0:
                continue
            chosen.append(int(k))
            taken = torch.cat([taken, box])
    return np.asarray(chosen, dtype=np.int64)


def paste(scene: Scene, db: ObjectPart, chosen: np.ndarray, grid: Grid, mode: str) -> Pasted:
    """Pastes the chosen objects into every sweep (each point to the sweep nearest its dt) and
    recasts every sweep from its own origin with Alg. 1 (the full recompute)."""
    if mode not in MODES:
        raise ValueError(f"augmentation mode must be one of {MODES}, got {mode!r}")
    dts = np.array([s[0, 4] if len(s) else 0.0 for s in scene.sweeps])
    q_points = [db.object_points(int(k)) for k in chosen]
    q_all = np.concatenate(q_points) if q_points else np.zeros((0, 5), np.float32)
    q_obj = np.concatenate([np.full(len(p), j) for j, p in enumerate(q_points)]) if q_points else np.zeros(0, int)
    q_sweep = np.abs(q_all[:, 4][:, None] - dts[None, :]).argmin(axis=1) if len(q_all) else np.zeros(0, int)
    boxes = db.box[chosen]
    sweeps, keep_p, keep_q, labels_per_sweep = [], [], [], []
    for s, (pts, origin) in enumerate(zip(scene.sweeps, scene.origins, strict=True)):
        mine = q_sweep == s
        q, obj = q_all[mine], q_obj[mine]
        if mode == "naive":  # plain copy-paste, as SECOND: scene points inside pasted boxes go
            inside = np.zeros(len(pts), bool)
            for b in boxes:
                inside |= points_in_box(pts, b)
            pts = pts[~inside]
        out = raycast.augmented_visibility(pts, q, obj, origin, grid, "naive" if mode == "naive" else mode)
        keep_p.append(out.keep_points)
        keep_q.append(out.keep_pasted)
        labels_per_sweep.append(out.labels)
        sweeps.append(np.concatenate([pts[out.keep_points], q[out.keep_pasted]]))  # pasted points keep their dt
    hits = sum((lab == 1).astype(np.uint8) for lab in labels_per_sweep)
    misses = sum((lab == -1).astype(np.uint8) for lab in labels_per_sweep)
    new_boxes = np.concatenate([scene.boxes, np.nan_to_num(np.concatenate([boxes[:, :7], db.velocity[chosen]], 1))])
    new_labels = np.concatenate([scene.labels, db.label[chosen]])
    return Pasted(Scene(sweeps, scene.origins, new_boxes, new_labels), raycast.TemporalCounts(hits, misses),
                  labels_per_sweep[0], keep_p, keep_q)


def flip(points: np.ndarray, boxes: np.ndarray, volume: np.ndarray, axis: str) -> tuple[np.ndarray, np.ndarray,
                                                                                        np.ndarray]:
    """Mirrors points (N, >=3), boxes (K, 9) and a (Z, Y, X) volume across the x = 0 ('x') or
    y = 0 ('y') plane; the grid must be symmetric about it."""
    points, boxes = points.copy(), boxes.copy()
    if axis == "x":
        points[:, 0] = -points[:, 0]
        boxes[:, 0] = -boxes[:, 0]
        boxes[:, 6] = np.pi - boxes[:, 6]
        boxes[:, 7] = -boxes[:, 7]
        volume = volume[:, :, ::-1]
    elif axis == "y":
        points[:, 1] = -points[:, 1]
        boxes[:, 1] = -boxes[:, 1]
        boxes[:, 6] = -boxes[:, 6]
        boxes[:, 8] = -boxes[:, 8]
        volume = volume[:, ::-1, :]
    else:
        raise ValueError(f"flip axis must be 'x' or 'y', got {axis!r}")
    boxes[:, 6] = np.arctan2(np.sin(boxes[:, 6]), np.cos(boxes[:, 6]))
    return points, boxes, np.ascontiguousarray(volume)
