"""Scoring a result file: the official nuScenes metrics, and paper Table 3's per-visibility AP.

Both return typed values (:class:`Scores`, :class:`VisibilityBreakdown`) and are written beside
the result file as JSON (``metrics.json`` keeps the devkit's own key names), which is what
``wysiwyg compare`` reads back.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from wysiwyg.model.submission import MAX_BOXES, to_global
from wysiwyg.pipeline.classes import DETECTION_CLASSES
from wysiwyg.pipeline.nuscenes_index import SampleIndex, as_text

PAPER_COLUMNS = ("car", "pedestrian", "barrier", "traffic_cone", "truck", "bus", "trailer", "construction_vehicle",
                 "motorcycle", "bicycle")  # the order of the paper's tables
TP_ERRORS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
VISIBILITY_CLASSES = ("car", "pedestrian")
VISIBILITY_LEVELS = ("1", "2", "3", "4")  # the nuScenes visibility tokens, as the breakdown's keys
VISIBILITY_BINS = ("0-40%", "40-60%", "60-80%", "80-100%")
MATCH_DISTANCE = 2.0  # m, centre distance under which a prediction counts as matching another level's box

# An evaluation folder: the result JSON, and what score_result writes beside it.
RESULT_FILE = "results_nusc.json"
METRICS_FILE = "metrics.json"
METRICS_TABLE_FILE = "metrics_table.txt"
VISIBILITY_FILE = "visibility.json"


@dataclass(frozen=True)
class Scores:
    """The official metrics of one result file (detection_cvpr_2019)."""

    mean_ap: float
    nd_score: float
    class_ap: dict[str, float]  # AP per class, averaged over the four distance thresholds
    class_tp_errors: dict[str, dict[str, float]]  # per class, TP_ERRORS
    tp_errors: dict[str, float]  # mean over the classes
    scored: bool = True  # False: no detection above the score threshold, nothing for the devkit to score

    @classmethod
    def nothing_detected(cls) -> Scores:
        """What an empty result scores (the devkit cannot score one: it reads the first box's class)."""
        return cls(0.0, 0.0, {c: 0.0 for c in DETECTION_CLASSES},
                   {c: {e: 1.0 for e in TP_ERRORS} for c in DETECTION_CLASSES}, {e: 1.0 for e in TP_ERRORS}, False)

    def to_json(self) -> dict:
        return {"mean_ap": self.mean_ap, "nd_score": self.nd_score, "mean_dist_aps": self.class_ap,
                "label_tp_errors": self.class_tp_errors, "tp_errors": self.tp_errors, "scored": self.scored}

    @classmethod
    def from_json(cls, data: dict) -> Scores:
        """From the devkit's metrics summary (or what :meth:`to_json` wrote)."""
        return cls(float(data["mean_ap"]), float(data["nd_score"]), dict(data["mean_dist_aps"]),
                   {c: dict(e) for c, e in data["label_tp_errors"].items()}, dict(data["tp_errors"]),
                   bool(data.get("scored", True)))


@dataclass(frozen=True)
class LevelAP:
    ap: float  # NaN where the level has no ground truth
    gt: int  # ground-truth boxes of the level
    share: float  # of the class's ground truth


@dataclass(frozen=True)
class VisibilityBreakdown:
    """Paper Table 3: per class (VISIBILITY_CLASSES), per level (VISIBILITY_LEVELS)."""

    protocol: str
    classes: dict[str, dict[str, LevelAP]]

    def to_json(self) -> dict:
        return {"protocol": self.protocol, "classes": {
            name: {lv: vars(row) for lv, row in rows.items()} for name, rows in self.classes.items()}}

    @classmethod
    def from_json(cls, data: dict) -> VisibilityBreakdown:
        return cls(data["protocol"], {name: {lv: LevelAP(**row) for lv, row in rows.items()}
                                      for name, rows in data["classes"].items()})


def official_metrics(result_path: Path, dataroot: Path, version: str, split: str, out_dir: Path,
                     render_curves: bool = False) -> Scores:
    """DetectionEval (detection_cvpr_2019) of a result file."""
    from nuscenes import NuScenes
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    result = json.loads(Path(result_path).read_text())
    if not any(result["results"].values()):
        return Scores.nothing_detected()
    nusc = NuScenes(version, str(dataroot), verbose=False)
    evaluator = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(result_path), split, str(out_dir),
                              verbose=False)
    return Scores.from_json(evaluator.main(render_curves=render_curves))


def metrics_table(scores: Scores) -> str:
    """Per-class AP and TP errors in the paper's column order, then mAP and NDS."""
    lines = [f"{'class':<22}{'AP':>7}" + "".join(f"{e[:-4].upper():>8}" for e in TP_ERRORS)]
    for name in PAPER_COLUMNS:
        errs = scores.class_tp_errors[name]
        lines.append(f"{name:<22}{scores.class_ap[name]:>7.3f}" + "".join(f"{errs[e]:>8.3f}" for e in TP_ERRORS))
    lines.append(f"mAP {scores.mean_ap:.4f}   NDS {scores.nd_score:.4f}   "
                 + "   ".join(f"m{e[:-4].upper()} {scores.tp_errors[e]:.3f}" for e in TP_ERRORS))
    return "\n".join(lines)


def _gt_boxes_by_level(index: SampleIndex, nusc) -> dict[int, object]:
    """EvalBoxes of the ground truth per visibility level (1..4), with the devkit's filters."""
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.data_classes import DetectionBox

    cfg = config_factory("detection_cvpr_2019")
    levels = {}
    for level in (1, 2, 3, 4):
        boxes = EvalBoxes()
        for i, token in enumerate(index.token):
            b = index.boxes(i)
            keep = (b.visibility == level) & (b.num_points > 0)
            g = to_global(np.concatenate([b.box, np.nan_to_num(b.velocity)], 1)[keep], index.lidar_to_ego[i],
                          index.ego_to_global[i])
            rows = [DetectionBox(sample_token=str(token), translation=tuple(g.translation[k]), size=tuple(g.size[k]),
                                 rotation=tuple(g.rotation[k]), velocity=tuple(g.velocity[k]),
                                 num_pts=int(b.num_points[keep][k]),
                                 detection_name=DETECTION_CLASSES[int(b.label[keep][k])],
                                 attribute_name=as_text(b.attribute[keep][k])) for k in range(int(keep.sum()))]
            boxes.add_boxes(str(token), rows)
        boxes = add_center_dist(nusc, boxes)
        levels[level] = filter_eval_boxes(nusc, boxes, cfg.class_range, verbose=False)
    return levels


def set_aside(predictions: list, ground_truth: list[tuple[float, float, int]], level: int) -> list:
    """The predictions that count at ``level``: those whose nearest ground-truth box (x, y, level)
    of their class lies within MATCH_DISTANCE and has another level are set aside."""
    if not ground_truth:
        return list(predictions)
    gt = np.asarray([(x, y) for x, y, _ in ground_truth])
    gt_level = np.asarray([lv for _, _, lv in ground_truth])
    kept = []
    for p in predictions:
        d = np.hypot(gt[:, 0] - p.translation[0], gt[:, 1] - p.translation[1])
        j = int(np.argmin(d))
        if d[j] < MATCH_DISTANCE and gt_level[j] != level:
            continue  # it found a box of another level
        kept.append(p)
    return kept


def visibility_breakdown(result_path: Path, index: SampleIndex, dataroot: Path, version: str) -> VisibilityBreakdown:
    """Paper Table 3: AP of cars and pedestrians per visibility level, and each level's share.

    Protocol: for level L, the ground truth is the boxes of level L; a prediction whose nearest
    ground-truth box of its class lies within 2 m and has another level is set aside, neither a
    true nor a false positive; the other predictions count as usual. AP is the devkit's (its
    filters, its four distance thresholds averaged).
    """
    from nuscenes import NuScenes
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes, load_prediction
    from nuscenes.eval.detection.algo import accumulate, calc_ap
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.data_classes import DetectionBox

    cfg = config_factory("detection_cvpr_2019")
    nusc = NuScenes(version, str(dataroot), verbose=False)
    levels = _gt_boxes_by_level(index, nusc)
    preds, _ = load_prediction(str(result_path), MAX_BOXES, DetectionBox, verbose=False)
    preds = filter_eval_boxes(nusc, add_center_dist(nusc, preds), cfg.class_range, verbose=False)
    classes: dict[str, dict[str, LevelAP]] = {}
    for name in VISIBILITY_CLASSES:
        total = sum(sum(b.detection_name == name for b in levels[lv].all) for lv in levels)
        rows = {}
        for level in (1, 2, 3, 4):
            kept = EvalBoxes()
            for token in preds.sample_tokens:
                near = [(g.translation[0], g.translation[1], lv) for lv, boxes in levels.items() for g in boxes[token]
                        if g.detection_name == name]
                kept.add_boxes(token, set_aside([p for p in preds[token] if p.detection_name == name], near, level))
            gt = levels[level]
            n_gt = sum(b.detection_name == name for b in gt.all)
            aps = [calc_ap(accumulate(gt, kept, name, cfg.dist_fcn_callable, th), cfg.min_recall, cfg.min_precision)
                   for th in cfg.dist_ths] if n_gt else [math.nan]
            rows[str(level)] = LevelAP(float(np.mean(aps)), int(n_gt), float(n_gt / total) if total else 0.0)
        classes[name] = rows
    return VisibilityBreakdown(visibility_breakdown.__doc__.split("Protocol: ")[1].strip(), classes)


def visibility_table(breakdown: VisibilityBreakdown) -> str:
    lines = [f"{'':<12}" + "".join(f"{b:>10}" for b in VISIBILITY_BINS)]
    for name, rows in breakdown.classes.items():
        lines.append(f"{name + ' AP':<12}" + "".join(f"{rows[lv].ap:>10.3f}" for lv in VISIBILITY_LEVELS))
        lines.append(f"{'  share':<12}" + "".join(f"{rows[lv].share:>10.1%}" for lv in VISIBILITY_LEVELS))
    return "\n".join(lines)


def score_result(result_path: Path, index: SampleIndex, dataroot: Path, version: str, split: str,
                 render_curves: bool = False) -> tuple[Scores, VisibilityBreakdown | None]:
    """Scores a result file and writes the metrics, their table and the per-visibility breakdown
    beside it; the breakdown is None when there was nothing to score."""
    out = Path(result_path).parent
    scores = official_metrics(result_path, dataroot, version, split, out, render_curves)
    (out / METRICS_FILE).write_text(json.dumps(scores.to_json(), indent=2))
    (out / METRICS_TABLE_FILE).write_text(metrics_table(scores) + "\n")
    if not scores.scored:
        return scores, None
    breakdown = visibility_breakdown(result_path, index, dataroot, version)
    (out / VISIBILITY_FILE).write_text(json.dumps(breakdown.to_json(), indent=2))
    return scores, breakdown
