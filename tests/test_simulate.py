"""The synthetic world in nuScenes format, read back through the official devkit."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from wysiwyg.cli.main import cli
from wysiwyg.pipeline.simulate import lidar
from wysiwyg.pipeline.simulate.writer import simulate_dataset, visibility_token

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
          "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")


def test_devkit_loads_the_mini_set_with_real_scene_names(mini_dataroot: Path, mini_nusc) -> None:
    from nuscenes.utils import splits

    for table in TABLES:
        assert (mini_dataroot / "v1.0-mini" / f"{table}.json").exists()
    names = [s["name"] for s in mini_nusc.scene]
    assert names == splits.mini_train + splits.mini_val
    assert len(mini_nusc.sample) == 10 * 4
    # every keyframe has 10 previous sweeps on disk, chained through sample_data.prev
    for sample in mini_nusc.sample:
        sd = mini_nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        for _ in range(10):
            assert sd["prev"], "a keyframe lacks one of its 10 previous sweeps"
            sd = mini_nusc.get("sample_data", sd["prev"])
            assert (mini_dataroot / sd["filename"]).stat().st_size > 0


def test_sweeps_look_like_an_hdl32e(mini_dataroot: Path, mini_nusc) -> None:
    counts = []
    for sd in mini_nusc.sample_data[::7]:
        pts = np.fromfile(mini_dataroot / sd["filename"], dtype=np.float32).reshape(-1, 5)
        counts.append(len(pts))
        ring = pts[:, 4]
        assert np.array_equal(ring, np.round(ring)) and ring.min() >= 0 and ring.max() <= 31
        assert np.linalg.norm(pts[:, :3], axis=1).max() < lidar.MAX_RANGE + 0.2
        assert pts[:, 3].min() >= 0
        # the low beams' most common return height, where they clear the ego's roof, is the
        # ground 1.84 m below the sensor
        low = (pts[:, 4] < 12) & (np.linalg.norm(pts[:, :3], axis=1) > 1.0)
        heights, edges = np.histogram(pts[low, 2], bins=np.arange(-3.0, 1.0, 0.05))
        assert abs(edges[np.argmax(heights)] + 0.025 + 1.84) < 0.08
    assert 25_000 < np.mean(counts) < 36_000


def _in_box_frame(points: np.ndarray, box) -> np.ndarray:
    return box.rotation_matrix.T @ (points[:3] - box.center[:, None])


def _inside(points: np.ndarray, box, margin: float) -> np.ndarray:
    local = _in_box_frame(points, box)
    half = np.array([box.wlh[1], box.wlh[0], box.wlh[2]])[:, None] / 2
    return np.all(np.abs(local) <= half + margin, axis=0)


def _shell_points(points: np.ndarray, box, boxes) -> int:
    """Points within 0.3 m of the box but outside it (and outside every other box), above ground."""
    local = _in_box_frame(points, box)
    half = np.array([box.wlh[1], box.wlh[0], box.wlh[2]])[:, None] / 2
    near = np.all(np.abs(local) <= half + 0.3, axis=0) & (local[2] > -half[2, 0] + 0.15)
    outside = ~_inside(points, box, 0.1)
    for other in boxes:
        if other is not box:
            outside &= ~_inside(points, other, 0.1)
    return int(np.count_nonzero(near & outside))


def test_multisweep_motion_compensation_keeps_static_objects_in_their_boxes(mini_nusc) -> None:
    """Points of a parked car from every one of 10 sweeps lie in its keyframe box."""
    from nuscenes.utils.data_classes import LidarPointCloud

    checked = 0
    for sample in mini_nusc.sample[1::4]:
        lidar_token = sample["data"]["LIDAR_TOP"]
        _, boxes, _ = mini_nusc.get_sample_data(lidar_token)
        for box in boxes:
            ann = mini_nusc.get("sample_annotation", box.token)
            if ann["category_name"] != "vehicle.car" or ann["num_lidar_pts"] < 150 or np.hypot(*box.center[:2]) > 25:
                continue
            if mini_nusc.get("attribute", ann["attribute_tokens"][0])["name"] != "vehicle.parked":
                continue
            pc, times = LidarPointCloud.from_file_multisweep(mini_nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=10)
            assert len(np.unique(times[0])) == 10
            assert _shell_points(pc.points, box, boxes) == 0, "points of a static car fall outside its box"
            if len(np.unique(times[0, _inside(pc.points, box, 0.1)])) == 10:
                checked += 1  # the car is seen in all 10 sweeps
            # the ego moved over a metre meanwhile, so uncompensated points would miss the box
            poses = [mini_nusc.get("ego_pose", mini_nusc.get("sample_data", t)["ego_pose_token"])["translation"]
                     for t in _sweep_tokens(mini_nusc, lidar_token, 10)]
            assert np.hypot(*(np.array(poses[0]) - poses[-1])[:2]) > 1.0
            break
    assert checked >= 5


def _sweep_tokens(nusc, token: str, n: int) -> list[str]:
    tokens = [token]
    while len(tokens) < n and nusc.get("sample_data", tokens[-1])["prev"]:
        tokens.append(nusc.get("sample_data", tokens[-1])["prev"])
    return tokens


def gt_result_json(nusc, split: str) -> dict:
    """The ground truth of a split written as a nuScenes detection result."""
    from nuscenes.eval.detection.utils import category_to_detection_name
    from nuscenes.utils.splits import create_splits_scenes

    scenes = set(create_splits_scenes()[split])
    results = {}
    for sample in nusc.sample:
        if nusc.get("scene", sample["scene_token"])["name"] not in scenes:
            continue
        boxes = []
        for token in sample["anns"]:
            ann = nusc.get("sample_annotation", token)
            name = category_to_detection_name(ann["category_name"])
            if name is None or ann["num_lidar_pts"] == 0:
                continue
            velocity = np.nan_to_num(nusc.box_velocity(token)[:2])
            attr = nusc.get("attribute", ann["attribute_tokens"][0])["name"] if ann["attribute_tokens"] else ""
            boxes.append({"sample_token": sample["token"], "translation": ann["translation"],
                          "size": ann["size"], "rotation": ann["rotation"],
                          "velocity": velocity.tolist(), "detection_name": name,
                          "detection_score": 1.0, "attribute_name": attr})
        results[sample["token"]] = boxes
    meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
    return {"meta": meta, "results": results}


def test_official_detection_eval_scores_ground_truth_perfectly(mini_nusc, tmp_path: Path) -> None:
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    result = gt_result_json(mini_nusc, "mini_val")
    classes = {b["detection_name"] for boxes in result["results"].values() for b in boxes}
    assert len(classes) == 10, f"mini_val lacks {10 - len(classes)} classes"
    path = tmp_path / "gt.json"
    path.write_text(json.dumps(result))
    evaluator = DetectionEval(mini_nusc, config_factory("detection_cvpr_2019"), str(path), "mini_val",
                              str(tmp_path / "eval"), verbose=False)
    metrics = evaluator.main(render_curves=False)
    assert metrics["mean_ap"] == pytest.approx(1.0)
    assert metrics["nd_score"] >= 0.99
    assert all(ap == pytest.approx(1.0) for ap in metrics["mean_dist_aps"].values())


def test_occlusion_is_real(mini_nusc) -> None:
    by_level: dict[str, list[int]] = {"1": [], "2": [], "3": [], "4": []}
    for sample in mini_nusc.sample:
        ego = mini_nusc.get("ego_pose", mini_nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        for token in sample["anns"]:
            ann = mini_nusc.get("sample_annotation", token)
            dist = np.hypot(*(np.array(ann["translation"][:2]) - ego["translation"][:2]))
            if ann["category_name"] == "vehicle.car" and 10 < dist < 30:
                by_level[ann["visibility_token"]].append(ann["num_lidar_pts"])
    occluded = by_level["1"] + by_level["2"]
    assert len(occluded) >= 20 and len(by_level["4"]) >= 20
    assert np.median(occluded) < 0.5 * np.median(by_level["4"])


def test_attributes_agree_with_motion(mini_nusc) -> None:
    seen = set()
    for ann in mini_nusc.sample_annotation:
        if not ann["attribute_tokens"]:
            continue
        attr = mini_nusc.get("attribute", ann["attribute_tokens"][0])["name"]
        speed = np.hypot(*mini_nusc.box_velocity(ann["token"])[:2])
        if not np.isfinite(speed):
            continue
        seen.add(attr)
        # the devkit's velocity is a difference over +-0.5 s: a walker starting to cross shows less
        if attr == "vehicle.moving":
            assert speed > 0.4, (attr, speed)
        if attr == "pedestrian.moving":
            assert speed > 0.15, (attr, speed)
        if attr in ("vehicle.parked", "vehicle.stopped", "cycle.without_rider", "pedestrian.standing",
                    "pedestrian.sitting_lying_down"):
            assert speed < 0.35, (attr, speed)
    assert {"vehicle.moving", "vehicle.parked", "pedestrian.moving", "pedestrian.standing",
            "cycle.with_rider", "cycle.without_rider"} <= seen


def test_visibility_token_rule() -> None:
    assert [visibility_token(f) for f in (0.0, 0.4, 0.41, 0.6, 0.79, 0.8, 0.81, 1.0)] == \
        ["1", "1", "2", "2", "3", "3", "4", "4"]


def test_ray_box_by_hand() -> None:
    box = np.array([10.0, 0.0, 0.0, 2.0, 4.0, 2.0, 0.0])  # w 2, l 4 along x
    assert lidar._ray_box(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, box) == pytest.approx(8.0)
    turned = box.copy()
    turned[6] = np.pi / 2  # length along y: the near face is at x = 9
    assert lidar._ray_box(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, turned) == pytest.approx(9.0)
    assert lidar._ray_box(0.0, 0.0, 0.0, 0.0, 1.0, 0.0, box) == np.inf
    assert lidar._ray_box(0.0, 0.0, 0.0, -1.0, 0.0, 0.0, box) == np.inf


def test_hidden_box_has_visibility_zero() -> None:
    front = [10.0, 0.0, 3.0, 4.0, 4.0, 6.0, 0.0]  # boxes stand on the ground, z = 0
    hidden = [20.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.0]
    side = [0.0, 15.0, 1.0, 2.0, 2.0, 2.0, 0.0]
    boxes = np.array([front, hidden, side])
    trace = lidar.trace_sweep(np.array([0.0, 0.0, 1.8]), 0.0, 0.0, boxes)
    frac = lidar.visible_fraction(trace, boxes, np.arange(3), np.array([0, 1, 2]))
    assert frac[0] == 1.0 and frac[1] == 0.0 and frac[2] == 1.0


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files(tmp_path: Path) -> None:
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        simulate_dataset(tmp_path / name, "v1.0-trainval", seed=seed, n_scenes=2, duration=0.5)
    a, b, c = (_digest(tmp_path / n) for n in "abc")
    assert a == b
    assert a != c
    names = json.loads((tmp_path / "a" / "v1.0-trainval" / "scene.json").read_text())
    assert [s["name"] for s in names] == ["scene-0001", "scene-0003"]  # first train, first val


def test_cli_simulate_preview_and_overwrite_rules(tmp_path: Path) -> None:
    runner = CliRunner()
    root = tmp_path / "ds"
    args = ["simulate", "--dataroot", str(root), "--version", "v1.0-trainval", "--scenes", "2",
            "--duration", "0.5", "--quiet"]
    res = runner.invoke(cli, [*args, "--preview", str(tmp_path / "bev.png")])
    assert res.exit_code == 0, res.output
    assert "wrote 2 scenes" in res.output
    assert (tmp_path / "bev.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    again = runner.invoke(cli, args)
    assert again.exit_code != 0 and "--overwrite" in again.output
    assert runner.invoke(cli, [*args, "--overwrite"]).exit_code == 0
    real = tmp_path / "real"
    (real / "v1.0-trainval").mkdir(parents=True)
    refused = runner.invoke(cli, [*args[:2], str(real), *args[3:], "--overwrite"])
    assert refused.exit_code != 0 and "did not write" in refused.output
    assert (real / "v1.0-trainval").exists()
    bad = runner.invoke(cli, ["simulate", "--dataroot", str(tmp_path / "x"), "--scenes", "3"])
    assert bad.exit_code == 2 and "v1.0-trainval" in bad.output


# Which half of the box stands taller: a car's cabin is set back, a truck's cab is lower than
# its cargo box, a construction vehicle's cab sits at the rear, a rider sits behind the middle of
# a cycle, whose handlebars are its top when it is parked.
TALLER_HALF = {("vehicle.car", False): "back", ("vehicle.truck", False): "back",
               ("vehicle.construction", False): "back", ("vehicle.bicycle", False): "back",
               ("vehicle.motorcycle", False): "back", ("vehicle.bicycle", True): "front",
               ("vehicle.motorcycle", True): "front"}


def test_the_heading_is_in_the_points(mini_nusc) -> None:
    """Point heights differ between the front and back halves of the simulated vehicles' boxes,
    the same way for most of them (occlusion hides parts of some), so one sweep tells the heading;
    a trailer's front end holds only its low drawbar."""
    from nuscenes.utils.data_classes import LidarPointCloud

    taller: dict[tuple[str, bool], list[bool]] = {key: [] for key in TALLER_HALF}
    drawbar_tops = []
    for sample in mini_nusc.sample:
        path, boxes, _ = mini_nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
        points = LidarPointCloud.from_file(path).points
        for box in boxes:
            ann = mini_nusc.get("sample_annotation", box.token)
            parked = any(mini_nusc.get("attribute", a)["name"] == "cycle.without_rider"
                         for a in ann["attribute_tokens"])
            local = _in_box_frame(points, box)[:, _inside(points, box, 0.02)]
            height = (local[2] + box.wlh[2] / 2) / box.wlh[2]  # 0 at the bottom, 1 at the top
            if ann["category_name"] == "vehicle.trailer":
                front_end = local[0] > box.wlh[1] * 0.38  # the last eighth of its length
                drawbar_tops += list(height[front_end])
                continue
            key = (ann["category_name"], parked)
            front, back = height[local[0] > 0], height[local[0] <= 0]
            if key in taller and min(front.size, back.size) >= 15:
                back_taller = back.mean() > front.mean()
                taller[key].append(back_taller == (TALLER_HALF[key] == "back"))
    for key, agree in taller.items():
        if key[0] in ("vehicle.car", "vehicle.truck"):
            assert len(agree) >= 10, (key, len(agree))
        if len(agree) >= 4:
            assert np.mean(agree) >= 0.7, (key, np.mean(agree), len(agree))
    assert len(drawbar_tops) >= 5 and max(drawbar_tops) < 0.35


def _range_stats(points: np.ndarray) -> dict[str, float]:
    """Range statistics of the returns beyond 1 m (nearer ones are the ego's own body, dropped
    by the pipeline's near radius): the median and the shares beyond 20, 30 and 50 m."""
    r = np.linalg.norm(points[:, :3], axis=1)
    r = r[r > 1.0]
    return {"median": float(np.median(r)), "beyond_20": float(np.mean(r > 20)),
            "beyond_30": float(np.mean(r > 30)), "beyond_50": float(np.mean(r > 50))}


# Stated tolerance of the synthetic keyframes' range statistics against the real sweep's
# (the real one: median 9.0 m, 22 % beyond 20 m, 12.4 % beyond 30 m, 3.9 % beyond 50 m).
RANGE_TOLERANCE = {"median": 1.0, "beyond_20": 0.05, "beyond_30": 0.03, "beyond_50": 0.02}


def test_range_statistics_are_the_real_sensors(mini_dataroot: Path, mini_nusc, real_sweep_path: Path) -> None:
    real = _range_stats(np.fromfile(real_sweep_path, dtype=np.float32).reshape(-1, 5))
    keyframes = [mini_nusc.get("sample_data", s["data"]["LIDAR_TOP"])["filename"] for s in mini_nusc.sample]
    sim = _range_stats(np.concatenate([np.fromfile(mini_dataroot / f, dtype=np.float32).reshape(-1, 5)
                                       for f in keyframes]))
    for key, tolerance in RANGE_TOLERANCE.items():
        assert abs(sim[key] - real[key]) <= tolerance, (key, sim[key], real[key])


def test_the_lowest_beams_end_on_the_egos_roof(mini_dataroot: Path, mini_nusc) -> None:
    sd = mini_nusc.get("sample_data", mini_nusc.sample[0]["data"]["LIDAR_TOP"])
    pts = np.fromfile(mini_dataroot / sd["filename"], dtype=np.float32).reshape(-1, 5)
    near = np.linalg.norm(pts[:, :3], axis=1) < 1.0
    assert near[pts[:, 4] == 0].mean() > 0.3  # the lowest beam: on the roof where it is long
    assert not near[pts[:, 4] >= 8].any()  # higher beams clear it


def test_a_part_hidden_behind_another_object_lowers_visibility() -> None:
    """An object of two parts counts a ray once, whichever of its parts it would hit."""
    body = [20.0, 0.0, 0.6, 2.0, 4.0, 1.2, 0.0]
    cabin = [20.0, 0.0, 1.5, 1.8, 2.0, 0.6, 0.0]  # overlaps the body seen from the sensor
    wall = [10.0, 0.0, 0.5, 0.3, 6.0, 1.0, np.pi / 2]  # hides the body, not the cabin
    boxes = np.array([body, cabin, wall])
    owner = np.array([0, 0, -1])
    open_view = lidar.trace_sweep(np.array([0.0, 0.0, 1.8]), 0.0, 0.0, boxes[:2])
    assert lidar.visible_fraction(open_view, boxes[:2], owner[:2], np.array([0]))[0] == 1.0
    hidden = lidar.trace_sweep(np.array([0.0, 0.0, 1.8]), 0.0, 0.0, boxes)
    frac = lidar.visible_fraction(hidden, boxes, owner, np.array([0]))[0]
    assert 0.0 < frac < 1.0
