"""The object database: the points of each annotated object, for object augmentation.

Per object with at least ``min_points`` points: the points of the keyframe and its sweeps that
lie in its box, in the keyframe lidar frame with their time lag (x, y, z, intensity, dt). A
moving object is cropped per sweep with that sweep's box (the keyframe box moved back along its
velocity by dt); a static one from the merged cloud with the keyframe box (SPEC section 4).

Stored in the visibility store under ``objects/``: ``points`` (P, 5) float32 flat, ``offsets``
(K + 1,) so that object k is ``points[offsets[k]:offsets[k+1]]``, and per object ``box`` (K, 7),
``velocity`` (K, 2), ``label`` (K,), ``num_points`` (K,), ``sample`` (K,) and ``token`` (K,).
Workers write one part per sample under ``object_parts/<sample>``; the client joins them in
sample order.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass, fields

import numba as nb
import numpy as np
import zarr
from wysiwyg.pipeline.nuscenes_index import Boxes

MOVING_SPEED = 0.5  # m/s: above it an object is cropped per sweep


@dataclass(frozen=True)
class ObjectPart:
    """The database objects of one sample (or, joined, of all samples)."""

    points: np.ndarray  # (P, 5) float32: x, y, z, intensity, dt
    offsets: np.ndarray  # (K + 1,) int64
    box: np.ndarray  # (K, 7) float64
    velocity: np.ndarray  # (K, 2) float64
    label: np.ndarray  # (K,) int64
    num_points: np.ndarray  # (K,) int64
    sample: np.ndarray  # (K,) int64
    token: np.ndarray  # (K,) str

    def __len__(self) -> int:
        return int(self.box.shape[0])

    def object_points(self, k: int) -> np.ndarray:
        return self.points[self.offsets[k]:self.offsets[k + 1]]


def points_in_box(points: np.ndarray, box: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Mask (N,) of the points (N, >=3) inside an oriented box (x, y, z, w, l, h, yaw)."""
    c, s = np.cos(box[6]), np.sin(box[6])
    d = points[:, :3] - box[:3]
    along = c * d[:, 0] + s * d[:, 1]
    across = -s * d[:, 0] + c * d[:, 1]
    return ((np.abs(along) <= box[4] / 2 + margin) & (np.abs(across) <= box[3] / 2 + margin)
            & (np.abs(d[:, 2]) <= box[5] / 2 + margin))


@nb.njit(cache=True, nogil=True, parallel=True)
def _in_boxes(points, boxes):
    """(K, N) mask of the points (N, >=3) inside each box (K, 7); a radius test skips most pairs."""
    n, k = points.shape[0], boxes.shape[0]
    out = np.zeros((k, n), dtype=np.bool_)
    for j in nb.prange(k):
        cx, cy, cz = boxes[j, 0], boxes[j, 1], boxes[j, 2]
        w, l, h, yaw = boxes[j, 3], boxes[j, 4], boxes[j, 5], boxes[j, 6]
        c, s = np.cos(yaw), np.sin(yaw)
        radius = 0.5 * np.sqrt(w * w + l * l)
        for i in range(n):
            dx = points[i, 0] - cx
            if abs(dx) > radius:
                continue
            dy = points[i, 1] - cy
            if abs(dy) > radius or abs(points[i, 2] - cz) > h / 2:
                continue
            if abs(c * dx + s * dy) <= l / 2 and abs(-s * dx + c * dy) <= w / 2:
                out[j, i] = True
    return out


def extract_objects(sweeps: list[np.ndarray], boxes: Boxes, sample: int, min_points: int) -> ObjectPart:
    """Crops the objects of one sample from its sweeps ((N, 5) each, keyframe frame, dt last)."""
    merged = np.concatenate(sweeps) if sweeps else np.zeros((0, 5), np.float32)
    velocity = np.nan_to_num(boxes.velocity)
    candidates = np.flatnonzero(boxes.num_points >= min_points)
    moving = candidates[np.hypot(velocity[candidates, 0], velocity[candidates, 1]) > MOVING_SPEED]
    static = np.setdiff1d(candidates, moving)
    found: dict[int, list[np.ndarray]] = {int(k): [] for k in candidates}
    if static.size:
        for k, mask in zip(static, _in_boxes(merged, boxes.box[static]), strict=True):
            found[int(k)].append(merged[mask])
    for pts in sweeps if moving.size else []:
        moved = boxes.box[moving].copy()
        moved[:, :2] -= velocity[moving] * (pts[0, 4] if len(pts) else 0.0)
        for k, mask in zip(moving, _in_boxes(pts, moved), strict=True):
            found[int(k)].append(pts[mask])
    chunks, offsets, keep = [], [0], []
    for k in candidates:
        inside = np.concatenate(found[int(k)]) if found[int(k)] else np.zeros((0, 5), np.float32)
        if len(inside) < min_points:
            continue
        chunks.append(inside.astype(np.float32))
        offsets.append(offsets[-1] + len(inside))
        keep.append(int(k))
    keep_idx = np.asarray(keep, dtype=np.int64)
    return ObjectPart(
        points=np.concatenate(chunks) if chunks else np.zeros((0, 5), np.float32),
        offsets=np.asarray(offsets, np.int64), box=boxes.box[keep_idx].reshape(-1, 7),
        velocity=boxes.velocity[keep_idx].reshape(-1, 2), label=boxes.label[keep_idx],
        num_points=np.diff(np.asarray(offsets, np.int64)), sample=np.full(len(keep), sample, np.int64),
        token=boxes.token[keep_idx].astype(str))


def _write(group: zarr.Group, part: ObjectPart) -> None:
    for f in fields(ObjectPart):
        data = np.asarray(getattr(part, f.name))
        if data.dtype.kind in "UO":
            arr = group.create_array(f.name, shape=data.shape, dtype=str, chunks=(max(1, data.shape[0]),),
                                     overwrite=True)
        else:
            arr = group.create_array(f.name, shape=data.shape, dtype=data.dtype,
                                     chunks=tuple(max(1, s) for s in data.shape), overwrite=True)
        if data.size:
            arr[...] = data.astype(object) if data.dtype.kind in "UO" else data


def _read(group: zarr.Group) -> ObjectPart:
    values = {f.name: group[f.name][...] for f in fields(ObjectPart)}
    values["token"] = values["token"].astype(str)
    return ObjectPart(**values)


def write_part(root: zarr.Group, sample: int, part: ObjectPart) -> None:
    """Worker side: one sample's objects under object_parts/<sample>."""
    _write(root.require_group("object_parts").require_group(str(sample)), part)


def join_parts(root: zarr.Group, samples: np.ndarray,
               progress: Callable[[Iterable[int]], Iterable[int]] | None = None) -> int:
    """Client side: joins the parts of the given samples, in order, into objects/; returns K.

    ``progress`` wraps the samples as they are read (a progress bar: trainval has 28,000 parts).
    """
    group = root["object_parts"] if "object_parts" in root else None
    parts = [_read(group[str(i)]) for i in (progress or iter)(samples) if group is not None and str(i) in group]
    if not parts:
        parts = [ObjectPart(np.zeros((0, 5), np.float32), np.zeros(1, np.int64), np.zeros((0, 7)),
                            np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
                            np.zeros(0, str))]
    bases = np.cumsum([0] + [p.offsets[-1] for p in parts[:-1]])
    joined = ObjectPart(
        points=np.concatenate([p.points for p in parts]),
        offsets=np.concatenate([[0]] + [p.offsets[1:] + b for p, b in zip(parts, bases, strict=True)]).astype(np.int64),
        **{f: np.concatenate([getattr(p, f) for p in parts]) for f in
           ("box", "velocity", "label", "num_points", "sample", "token")})
    _write(root.require_group("objects"), joined)
    return len(joined)


def drop_parts(root: zarr.Group, path) -> None:
    """Removes object_parts/ once joined (its files live under the store's folder)."""
    if "object_parts" in root:
        shutil.rmtree(path / "object_parts", ignore_errors=True)


def open_objects(root: zarr.Group) -> ObjectPart:
    """The joined database of a store."""
    if "objects" not in root:
        raise KeyError("this store has no object database: preprocess the train split")
    return _read(root["objects"])
