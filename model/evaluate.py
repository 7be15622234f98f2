"""Detections -> the nuScenes result JSON (global frame), scored with the official devkit.

Boxes go lidar -> ego (calibrated_sensor) -> global (ego_pose) with the 4x4s stored in the index;
sizes are written as w, l, h, rotations as quaternions w, x, y, z; attributes come from the
predicted velocity as mmdetection3d does; at most 500 boxes per sample; every sample of the split
is present.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from wysiwyg.model.predict import Detections
from wysiwyg.pipeline.classes import DETECTION_CLASSES
from wysiwyg.pipeline.nuscenes_index import SampleIndex

MAX_BOXES = 500
_VEHICLES = ("car", "construction_vehicle", "bus", "truck", "trailer")
_DEFAULT_ATTRIBUTE = {"car": "vehicle.parked", "pedestrian": "pedestrian.moving", "trailer": "vehicle.parked",
                      "truck": "vehicle.parked", "bus": "vehicle.moving", "motorcycle": "cycle.without_rider",
                      "construction_vehicle": "vehicle.parked", "bicycle": "cycle.without_rider", "barrier": "",
                      "traffic_cone": ""}


def attribute_for(name: str, velocity: np.ndarray) -> str:
    """mmdetection3d's rule: moving above 0.2 m/s, else the class's resting attribute."""
    if float(np.hypot(*velocity[:2])) > 0.2:
        if name in _VEHICLES:
            return "vehicle.moving"
        if name in ("bicycle", "motorcycle"):
            return "cycle.with_rider"
        return _DEFAULT_ATTRIBUTE[name]
    if name == "pedestrian":
        return "pedestrian.standing"
    if name == "bus":
        return "vehicle.stopped"
    return _DEFAULT_ATTRIBUTE[name]


@dataclass(frozen=True)
class GlobalBoxes:
    translation: np.ndarray  # (M, 3)
    size: np.ndarray  # (M, 3) w, l, h
    rotation: np.ndarray  # (M, 4) w, x, y, z
    velocity: np.ndarray  # (M, 2)


def to_global(boxes: np.ndarray, lidar_to_ego: np.ndarray, ego_to_global: np.ndarray) -> GlobalBoxes:
    """Boxes (M, 9) in the keyframe lidar frame -> the global frame."""
    from pyquaternion import Quaternion

    m = ego_to_global @ lidar_to_ego
    centres = boxes[:, :3] @ m[:3, :3].T + m[:3, 3]
    rotations = []
    for yaw in boxes[:, 6]:
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        q = Quaternion(matrix=m[:3, :3] @ local, atol=1e-6, rtol=1e-6)
        rotations.append([q.w, q.x, q.y, q.z])
    velocity = np.concatenate([boxes[:, 7:9], np.zeros((len(boxes), 1))], 1) @ m[:3, :3].T
    return GlobalBoxes(centres, boxes[:, 3:6], np.asarray(rotations).reshape(-1, 4), velocity[:, :2])


def result_json(index: SampleIndex, detections: dict[str, Detections]) -> dict:
    """The nuScenes detection result for every sample of the index (missing ones get no boxes)."""
    results = {}
    for i, token in enumerate(index.token):
        det = detections.get(str(token))
        boxes = []
        if det is not None and len(det.scores):
            order = np.argsort(-det.scores, kind="stable")[:MAX_BOXES]
            g = to_global(det.boxes[order], index.lidar_to_ego[i], index.ego_to_global[i])
            for k, j in enumerate(order):
                name = DETECTION_CLASSES[int(det.labels[j])]
                boxes.append({"sample_token": str(token), "translation": g.translation[k].tolist(),
                              "size": np.maximum(g.size[k], 1e-3).tolist(), "rotation": g.rotation[k].tolist(),
                              "velocity": g.velocity[k].tolist(), "detection_name": name,
                              "detection_score": float(max(det.scores[j], 1e-6)),
                              "attribute_name": attribute_for(name, g.velocity[k])})
        results[str(token)] = boxes
    meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
    return {"meta": meta, "results": results}


def write_result(path: Path, result: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result))
    return path


def official_metrics(result_path: Path, dataroot: Path, version: str, split: str, out_dir: Path,
                     render_curves: bool = False) -> dict:
    """DetectionEval (detection_cvpr_2019) of a result file: the devkit's metrics summary."""
    from nuscenes import NuScenes
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    result = json.loads(Path(result_path).read_text())
    if not any(result["results"].values()):
        # the devkit cannot score an empty result (it looks for the class of the first box)
        return {"mean_ap": 0.0, "nd_score": 0.0, "mean_dist_aps": {c: 0.0 for c in DETECTION_CLASSES},
                "label_tp_errors": {c: {e: 1.0 for e in TP_ERRORS} for c in DETECTION_CLASSES},
                "tp_errors": {e: 1.0 for e in TP_ERRORS}, "note": "no detections above the score threshold"}
    nusc = NuScenes(version, str(dataroot), verbose=False)
    evaluator = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(result_path), split, str(out_dir),
                              verbose=False)
    return evaluator.main(render_curves=render_curves)


PAPER_COLUMNS = ("car", "pedestrian", "barrier", "traffic_cone", "truck", "bus", "trailer", "construction_vehicle",
                 "motorcycle", "bicycle")  # the order of the paper's tables
TP_ERRORS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")


def metrics_table(metrics: dict) -> str:
    """Per-class AP and TP errors in the paper's column order, then mAP and NDS."""
    lines = [f"{'class':<22}{'AP':>7}" + "".join(f"{e[:-4].upper():>8}" for e in TP_ERRORS)]
    for name in PAPER_COLUMNS:
        ap = metrics["mean_dist_aps"][name]
        errs = metrics["label_tp_errors"][name]
        lines.append(f"{name:<22}{ap:>7.3f}" + "".join(f"{errs[e]:>8.3f}" for e in TP_ERRORS))
    lines.append(f"mAP {metrics['mean_ap']:.4f}   NDS {metrics['nd_score']:.4f}   "
                 + "   ".join(f"m{e[:-4].upper()} {metrics['tp_errors'][e]:.3f}" for e in TP_ERRORS))
    return "\n".join(lines)


def load_run(run: Path):
    """(config, model with the run's last weights) of a training run folder."""
    import torch
    from wysiwyg.model.train import build_model
    from wysiwyg.pipeline.config import config_from_dict

    saved = json.loads((Path(run) / "config.json").read_text())
    cfg = config_from_dict(saved["config"], source=str(Path(run) / "config.json"), name=saved["config"]["name"])
    model = build_model(cfg)
    state = torch.load(Path(run) / "checkpoint_last.pt", map_location="cpu", weights_only=False)
    model.load_state_dict(state["model"])
    return cfg, model


def predict_store(model, cfg, store: Path, batch_size: int = 2, device: str = "cpu",
                  sweeps: int | None = None) -> dict[str, Detections]:
    """Detections for every complete sample of a store (the model in eval mode)."""
    import torch
    from torch.utils.data import DataLoader
    from wysiwyg.model.dataset import Collate, StoreDataset
    from wysiwyg.model.network import head_anchors
    from wysiwyg.model.predict import decode
    from wysiwyg.model.train import _to

    dataset = StoreDataset(store, cfg, train=False, sweeps=sweeps)
    anchors = head_anchors(cfg.grid, cfg.detector)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=Collate(cfg, anchors, train=False))
    model = model.to(device).eval()
    out: dict[str, Detections] = {}
    with torch.no_grad():
        for batch in loader:
            output = model(_to(batch.pillars, torch.device(device)), batch.visibility.to(device), batch.size)
            for token, det in zip(batch.tokens, decode(output, anchors), strict=True):
                out[token] = det
    return out


VISIBILITY_CLASSES = ("car", "pedestrian")
VISIBILITY_LEVELS = ("1", "2", "3", "4")  # the nuScenes visibility tokens, as the breakdown's keys
VISIBILITY_BINS = ("0-40%", "40-60%", "60-80%", "80-100%")
MATCH_DISTANCE = 2.0  # m, centre distance under which a prediction counts as matching another level's box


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
                                 attribute_name=b.attribute[keep][k]) for k in range(int(keep.sum()))]
            boxes.add_boxes(str(token), rows)
        boxes = add_center_dist(nusc, boxes)
        levels[level] = filter_eval_boxes(nusc, boxes, cfg.class_range, verbose=False)
    return levels


def visibility_breakdown(result_path: Path, index: SampleIndex, dataroot: Path, version: str) -> dict:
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
    out: dict = {"protocol": visibility_breakdown.__doc__.split("Protocol: ")[1].strip(), "classes": {}}
    for name in VISIBILITY_CLASSES:
        total = sum(sum(b.detection_name == name for b in levels[lv].all) for lv in levels)
        rows = {}
        for level in (1, 2, 3, 4):
            kept = EvalBoxes()
            for token in preds.sample_tokens:
                near = [(g.translation[0], g.translation[1], lv) for lv, boxes in levels.items() for g in boxes[token]
                        if g.detection_name == name]
                mine = []
                for p in preds[token]:
                    if p.detection_name != name:
                        continue
                    if near:
                        d = [np.hypot(p.translation[0] - x, p.translation[1] - y) for x, y, _ in near]
                        j = int(np.argmin(d))
                        if d[j] < MATCH_DISTANCE and near[j][2] != level:
                            continue  # it found a box of another level: set aside
                    mine.append(p)
                kept.add_boxes(token, mine)
            gt = levels[level]
            n_gt = sum(b.detection_name == name for b in gt.all)
            aps = [calc_ap(accumulate(gt, kept, name, cfg.dist_fcn_callable, th), cfg.min_recall, cfg.min_precision)
                   for th in cfg.dist_ths] if n_gt else [float("nan")]
            rows[str(level)] = {"ap": float(np.mean(aps)), "gt": int(n_gt),
                                "share": float(n_gt / total) if total else 0.0}
        out["classes"][name] = rows
    return out


def visibility_table(breakdown: dict) -> str:
    lines = [f"{'':<12}" + "".join(f"{b:>10}" for b in VISIBILITY_BINS)]
    for name, rows in breakdown["classes"].items():
        lines.append(f"{name + ' AP':<12}" + "".join(f"{rows[lv]['ap']:>10.3f}" for lv in VISIBILITY_LEVELS))
        lines.append(f"{'  share':<12}" + "".join(f"{rows[lv]['share']:>10.1%}" for lv in VISIBILITY_LEVELS))
    return "\n".join(lines)


# An evaluation folder: the result JSON, and what score_result writes beside it (read by compare).
RESULT_FILE = "results_nusc.json"
METRICS_FILE = "metrics.json"
METRICS_TABLE_FILE = "metrics_table.txt"
VISIBILITY_FILE = "visibility.json"


def score_result(result_path: Path, index: SampleIndex, dataroot: Path, version: str, split: str,
                 render_curves: bool = False) -> tuple[dict, dict | None]:
    """Scores a result file and writes the metrics, their table and the per-visibility breakdown
    beside it; returns (metrics, breakdown), the breakdown None when there was nothing to score."""
    out = Path(result_path).parent
    metrics = official_metrics(result_path, dataroot, version, split, out, render_curves)
    (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2))
    (out / METRICS_TABLE_FILE).write_text(metrics_table(metrics) + "\n")
    if "note" in metrics:
        return metrics, None
    breakdown = visibility_breakdown(result_path, index, dataroot, version)
    (out / VISIBILITY_FILE).write_text(json.dumps(breakdown, indent=2))
    return metrics, breakdown
