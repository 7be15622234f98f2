"""Augmentation: object sampling from the database, pasting with Alg. 1, random flips.

Every function takes its randomness as an argument (a numpy Generator), so a sample's
augmentation is a function of its seed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from wysiwyg.model.boxes import bev_corners, bev_overlaps
from wysiwyg.pipeline import raycast
from wysiwyg.pipeline.classes import DETECTION_CLASSES
from wysiwyg.pipeline.config import Augment, AugmentConfig, Grid
from wysiwyg.pipeline.objects import ObjectDatabase, points_in_box
from wysiwyg.pipeline.online import OnlineScratch, online_codes
from wysiwyg.pipeline.store import HIT_STEP, MISS_STEP, decode_counts, encode_counts
from wysiwyg.pipeline.sweeps import DT, SAMPLE_COLUMNS, SampleSweeps
from wysiwyg.pipeline.traversal import ngjit

# Both paths are exact. The online pass re-traces the rays in the pasted objects' angular
# footprint, so its cost follows that footprint, not the object count; the full recompute costs
# about a plain raycast plus the pasted rays whatever the footprint (1.2-1.7x of one at the paper
# grid). Measured on the paper grid (bench/loader_bench.py --samples 80, 0 to 6 objects, Intel
# Xeon Ice Lake VM): the online pass is 0.3-0.7x of the full recompute while the objects' summed
# azimuth span stays under 1 rad, 0.5-1.2x up to 1.3 rad, and 0.7-2.2x beyond; a box within 3 m
# of the sensor puts most directions in its window. These thresholds, fitted on either half of
# those samples, did best on the other half too (0.52-0.66x of a raycast against 0.58-0.72x with
# the 2.5 rad and 2 m fitted earlier on a Zen 3 VM, where the one-ray walks were cheaper). At the
# tiny grid the full recompute is cheaper whatever the count.
ONLINE_MAX_SPAN = 1.3  # rad, the pasted boxes' azimuth spans summed, seen from the keyframe sensor
ONLINE_MIN_DISTANCE = 3.0  # m, the nearest pasted box corner from the keyframe sensor (BEV)
ONLINE_MIN_VOXELS = 2_000_000


def pasted_footprint(boxes: np.ndarray) -> tuple[float, float]:
    """What the online pass's cost follows, for boxes (K, >=7) seen from the keyframe sensor: their
    azimuth spans summed (rad) and the nearest corner's distance (m, BEV; inf with no boxes)."""
    corners = bev_corners(np.asarray(boxes)[:, :7].reshape(-1, 7)) if len(boxes) else np.zeros((0, 4, 2))
    nearest = float(np.hypot(corners[..., 0], corners[..., 1]).min()) if len(corners) else float("inf")
    span = 0.0
    for c in corners:
        azimuth = np.sort(np.arctan2(c[:, 1], c[:, 0]))
        gaps = np.diff(np.concatenate([azimuth, azimuth[:1] + 2 * np.pi]))
        span += 2 * np.pi - gaps.max()  # the smallest arc holding the four corners
    return span, nearest


def online_pays(boxes: np.ndarray, grid: Grid) -> bool:
    """The measured cost model: whether the online pass beats the full recompute for pasting these
    boxes (K, >=7) on this grid."""
    if np.prod(grid.shape) < ONLINE_MIN_VOXELS:
        return False
    span, nearest = pasted_footprint(boxes)
    return nearest >= ONLINE_MIN_DISTANCE and span <= ONLINE_MAX_SPAN


@dataclass(frozen=True)
class Scene:
    """One training sample in the keyframe lidar frame."""

    sample: SampleSweeps  # the scene's own points of every sweep as read, keyframe first
    boxes: np.ndarray  # (K, 9): x, y, z, w, l, h, yaw, vx, vy (velocity NaN -> 0)
    labels: np.ndarray  # (K,) class index
    weights: np.ndarray  # (K,) loss weight of each box (pasted ones: AugmentConfig.pasted_weight)
    pasted: np.ndarray = field(default_factory=lambda: np.zeros((0, len(SAMPLE_COLUMNS)), np.float32))
    # (M, 5) SAMPLE_COLUMNS: the pasted points that survive Alg. 1, in sweep order
    keep_points: list[np.ndarray] | None = None  # per sweep, which of sample's points survive Alg. 1
    # (None: all); masks, not copies, as the network's points are one copy of them anyway

    def network_points(self) -> np.ndarray:
        """(N, 4) x, y, z, dt in the order pillars are filled: keyframe, older sweeps, pasted last."""
        return self.sample.network_points(self.keep_points, self.pasted)


@dataclass(frozen=True)
class Pasted:
    """The result of pasting: the scene's sweeps and the kept pasted points, and the volume."""

    scene: Scene
    codes: np.ndarray  # uint8 (Z, Y, X): the counts over all sweeps after Alg. 1, as the store codes them
    instantaneous: np.ndarray | None  # int8, the keyframe sweep after Alg. 1 (full recompute, or one sweep)
    keep_points: list[np.ndarray]  # per sweep: which original points survive
    keep_pasted: list[np.ndarray]  # per sweep: which pasted points survive


def sample_objects(db: ObjectDatabase, boxes: np.ndarray, labels: np.ndarray, cfg: AugmentConfig,
                   rng: np.random.Generator) -> np.ndarray:
    """Indices of database objects to paste at their original pose, as the release samples them
    (SECOND's database sampler): per configured class, max_per_class minus the number of that class
    among the scene's boxes (K, >=7) and labels (K,), drawn at once without replacement from the
    objects with at least min_points points; a drawn object is dropped when its rotated BEV box
    overlaps a scene box or an object kept before it (no retries)."""
    drawn: list[np.ndarray] = []
    for name in cfg.classes:
        label = DETECTION_CLASSES.index(name)
        want = cfg.max_per_class - int((np.asarray(labels) == label).sum())
        pool = db.of_class(label, cfg.min_points)
        if want <= 0 or pool.size == 0:
            continue
        drawn.append(rng.choice(pool, size=min(want, pool.size), replace=False))
    if not drawn:
        return np.zeros(0, np.int64)
    candidates = np.concatenate(drawn)
    # the draws do not depend on which are kept, so every overlap is computed at once (the sampler: 0.3 ms an item)
    cand_boxes = db.box(candidates)[:, :7]
    hits_scene = bev_overlaps(cand_boxes, np.asarray(boxes, np.float64)[:, :7].reshape(-1, 7)).any(axis=1)
    hits_other = bev_overlaps(cand_boxes, cand_boxes)
    chosen: list[int] = []
    for j in range(len(candidates)):
        if not hits_scene[j] and not hits_other[j, chosen].any():
            chosen.append(j)
    return candidates[chosen].astype(np.int64)


def split_pasted(scene: Scene, db: ObjectDatabase, chosen: np.ndarray, mode: str
                 ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Per sweep: the scene points naive mode drops (inside a pasted box, as SECOND), the pasted
    points (each to the sweep nearest its dt, keeping its dt) and their object numbers."""
    dts = scene.sample.dts
    q_points = db.points_of(chosen)
    q_all = np.concatenate(q_points) if q_points else np.zeros((0, 5), np.float32)
    q_obj = np.repeat(np.arange(len(q_points)), [len(p) for p in q_points])
    q_sweep = nearest_sweep(q_all[:, DT], dts)
    removed = []
    for pts in scene.sample.points:
        inside = np.zeros(len(pts), bool)
        if mode == "naive":
            for b in db.box(chosen):
                inside |= points_in_box(pts, b)
        removed.append(inside)
    order = np.argsort(q_sweep, kind="stable")  # by sweep, each sweep's points in their order
    cuts = np.cumsum(np.bincount(q_sweep, minlength=len(dts)))[:-1]
    return removed, np.split(q_all[order], cuts), np.split(q_obj[order], cuts)


@ngjit
def _nearest_sweeps(dt, dts, out):
    """out[i] = the first s minimising |dt[i] - dts[s]| (numpy's argmin of the distances)."""
    for i in range(dt.shape[0]):
        best, best_d = 0, abs(dt[i] - dts[0])
        for s in range(1, dts.shape[0]):
            d = abs(dt[i] - dts[s])
            if d < best_d:
                best, best_d = s, d
        out[i] = best


def nearest_sweep(dt: np.ndarray, dts: np.ndarray) -> np.ndarray:
    """The sweep whose dt is nearest each dt (the earlier sweep on a tie): |dt - dts|.argmin(axis=1),
    in one loop (a sample's 11 sweeps, tens of thousands of pasted points: numpy's searchsorted and
    its fix-ups took 3.4 ms an item)."""
    dt = np.ascontiguousarray(dt, np.float64).reshape(-1)
    out = np.zeros(len(dt), np.int64)
    if len(dts) and len(dt):
        _nearest_sweeps(dt, np.ascontiguousarray(dts, np.float64), out)
    return out


class PasteScratch:
    """The working arrays of both Alg. 1 paths for one grid, made on first use; one per process
    (DataLoader workers make their own)."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self._online: OnlineScratch | None = None
        self._full: raycast.AugmentScratch | None = None

    @property
    def online(self) -> OnlineScratch:
        if self._online is None:
            self._online = OnlineScratch(self.grid)
        return self._online

    @property
    def full(self) -> raycast.AugmentScratch:
        if self._full is None:
            self._full = raycast.AugmentScratch(self.grid)
        return self._full


def paste(scene: Scene, db: ObjectDatabase, chosen: np.ndarray, grid: Grid, mode: str,
          cached: Callable[[], np.ndarray] | None = None, scratch: PasteScratch | None = None,
          weight: float = 1.0, path: str = "auto") -> Pasted:
    """Pastes the chosen objects into every sweep and applies Alg. 1 to every sweep, each cast
    from its own origin: with ``cached`` (which reads the scene's own counts, unclamped, as the
    store codes them, into an array the pass may overwrite; called only when the online pass is
    taken) and when :func:`online_pays` for the chosen boxes, by the online pass; otherwise by
    the full recompute, one pass over all sweeps. The two agree exactly; both work in the caller's
    ``scratch``. The pasted boxes get the loss ``weight``. ``path`` "full" or "online" forces one
    of the two (benchmarks)."""
    if mode == Augment.NONE.value:
        raise ValueError("paste needs a pasting mode: naive, culling or drilling")
    if scene.keep_points is not None:
        raise ValueError("paste takes a scene as read: this one's points were already filtered by Alg. 1")
    removed, pasted, objects = split_pasted(scene, db, chosen, mode)
    online = cached is not None and (path == "online" or (path == "auto"
                                                          and online_pays(db.box(chosen).reshape(-1, 7), grid)))
    scratch = scratch if scratch is not None and scratch.grid == grid else PasteScratch(grid)
    if online:
        codes = np.ascontiguousarray(cached(), np.uint8).reshape(grid.shape)
        keep_p, keep_q = online_codes(codes, scene.sample.points, removed, pasted, objects, scene.sample.origins,
                                      grid, mode, scratch.online)
    else:
        args = (scene.sample.points, removed, pasted, objects, scene.sample.origins, grid)
        if raycast.codes_hold(len(scene.sample), HIT_STEP, MISS_STEP):  # the counts fit whatever the labels
            codes, keep_p, keep_q = raycast.augmented_codes(*args, HIT_STEP, MISS_STEP, mode, scratch.full)
        else:  # (encode_counts refuses counts that do not fit)
            out = raycast.augmented_counts(*args, mode, scratch.full)
            codes, keep_p, keep_q = encode_counts(out.counts), out.keep_points, out.keep_pasted
    keyframe = decode_counts(codes).labels() if len(scene.sample) == 1 else None  # one sweep: the keyframe's volume
    kept_pasted = np.concatenate([scene.pasted] + [np.compress(kq, q, axis=0) for q, kq in zip(pasted, keep_q,
                                                                                              strict=True)])
    new_boxes = np.concatenate([scene.boxes, np.nan_to_num(np.concatenate([db.box(chosen), db.velocity(chosen)], 1))])
    new_labels = np.concatenate([scene.labels, db.label[chosen]])
    new_weights = np.concatenate([scene.weights, np.full(len(chosen), weight)])
    return Pasted(Scene(scene.sample, new_boxes, new_labels, new_weights, kept_pasted, keep_p), codes, keyframe,
                  keep_p, keep_q)


@ngjit
def _reversed_rows(rows, out):
    """out[i, j] = rows[i, n - 1 - j]: numpy copies a reversed innermost axis element by element
    (5-12 ms on a 5 MB uint8 volume, against 0.3 ms here: unsigned indices, which need no
    negative-index wrap, let LLVM vectorise the loop)."""
    n = rows.shape[1]
    for i in range(rows.shape[0]):
        row, dest = rows[i], out[i]
        for j in range(n):
            dest[np.uint64(j)] = row[np.uint64(n - 1 - j)]


def mirrored(volume: np.ndarray, axis: str) -> np.ndarray:
    """A (Z, Y, X) volume mirrored along x ('x') or y ('y'), as a new C-contiguous array."""
    volume = np.ascontiguousarray(volume)
    if axis == "x":
        out = np.empty_like(volume)
        _reversed_rows(volume.reshape(-1, volume.shape[-1]), out.reshape(-1, volume.shape[-1]))
        return out
    if axis == "y":
        return np.ascontiguousarray(volume[:, ::-1, :])  # whole rows: numpy copies them as blocks
    raise ValueError(f"flip axis must be 'x' or 'y', got {axis!r}")


def flip(points: np.ndarray, boxes: np.ndarray, volume: np.ndarray, axis: str) -> tuple[np.ndarray, np.ndarray,
                                                                                        np.ndarray]:
    """Mirrors points (N, >=3), boxes (K, 9) and a (Z, Y, X) volume across the x = 0 ('x') or
    y = 0 ('y') plane; the grid must be symmetric about it."""
    if axis not in ("x", "y"):
        raise ValueError(f"flip axis must be 'x' or 'y', got {axis!r}")
    points, boxes = points.copy(), boxes.copy()
    if axis == "x":
        points[:, 0] = -points[:, 0]
        boxes[:, 0] = -boxes[:, 0]
        boxes[:, 6] = np.pi - boxes[:, 6]
        boxes[:, 7] = -boxes[:, 7]
    else:
        points[:, 1] = -points[:, 1]
        boxes[:, 1] = -boxes[:, 1]
        boxes[:, 6] = -boxes[:, 6]
        boxes[:, 8] = -boxes[:, 8]
    boxes[:, 6] = np.arctan2(np.sin(boxes[:, 6]), np.cos(boxes[:, 6]))
    return points, boxes, mirrored(volume, axis)
