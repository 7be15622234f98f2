"""Writes simulated scenes in the nuScenes on-disk format that nuscenes-devkit 1.2.0 reads.

Layout: ``<dataroot>/<version>/*.json`` (the 13 tables), ``samples/LIDAR_TOP`` (keyframes, 2 Hz),
``sweeps/LIDAR_TOP`` (the 20 Hz sweeps between them, and 10 before the first keyframe) and
``maps/``. Tokens are md5 digests of the seed and the record's identity, so that the same seed
gives byte-identical files.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from wysiwyg.pipeline.classes import ATTRIBUTES
from wysiwyg.pipeline.simulate import lidar
from wysiwyg.pipeline.simulate.world import VEHICLE, SceneLayout, build_scene

SWEEP_HZ = 20
SWEEPS_PER_KEYFRAME = 10  # 2 Hz keyframes
LEAD_SWEEPS = 10  # sweeps recorded before the first keyframe
ANNOTATION_RANGE = 60.0  # m from the ego within which objects are annotated
LIDAR_TRANSLATION = (0.986, 0.0, 1.84)  # LIDAR_TOP in the ego frame
LIDAR_YAW = -np.pi / 2  # lidar x points to the ego's right
# The ego's roof and the sensor's mount under LIDAR_TOP, (w, l, top z) centred under the sensor:
# the lowest beams end on it within a metre, as in real sweeps (where the pipeline drops them).
EGO_ROOF = (0.9, 1.2, 1.56)
BASE_TIMESTAMP = 1532402927647951  # microseconds
LOCATIONS = ("singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage")

CATEGORIES = (
    "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.wheelchair",
    "human.pedestrian.stroller", "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer", "human.pedestrian.construction_worker", "animal",
    "vehicle.car", "vehicle.motorcycle", "vehicle.bicycle", "vehicle.bus.bendy",
    "vehicle.bus.rigid", "vehicle.truck", "vehicle.construction", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "vehicle.trailer", "movable_object.barrier",
    "movable_object.trafficcone", "movable_object.pushable_pullable", "movable_object.debris",
    "static_object.bicycle_rack",
)
# visibility token -> (level, upper bound of the visible fraction)
VISIBILITY_LEVELS = {"1": ("v0-40", 0.4), "2": ("v40-60", 0.6), "3": ("v60-80", 0.8), "4": ("v80-100", 1.0)}


def visibility_token(fraction: float) -> str:
    """nuScenes visibility token from the fraction of an object's rays that are not occluded."""
    for token, (_, upper) in VISIBILITY_LEVELS.items():
        if fraction <= upper:
            return token
    return "4"


@dataclass(frozen=True)
class SimulationSummary:
    dataroot: Path
    version: str
    scenes: int
    samples: int
    sweeps: int
    annotations: int
    points_per_sweep: float


def scene_names(version: str, n_scenes: int | None) -> list[tuple[str, str]]:
    """(scene name, split) pairs with the real nuScenes names for the version."""
    from nuscenes.utils import splits

    if version == "v1.0-mini":
        names = [(n, "mini_train") for n in splits.mini_train] + [(n, "mini_val") for n in splits.mini_val]
        if n_scenes is not None and n_scenes != len(names):
            raise ValueError("v1.0-mini always has its 10 scenes; use --version v1.0-trainval --scenes N")
        return names
    if version == "v1.0-trainval":
        n = 10 if n_scenes is None else n_scenes
        if not 2 <= n <= len(splits.train) + len(splits.val):
            raise ValueError(f"--scenes must be between 2 and 850 for v1.0-trainval, got {n}")
        n_val = max(1, round(n / 5))
        return [(s, "train") for s in splits.train[: n - n_val]] + [(s, "val") for s in splits.val[:n_val]]
    raise ValueError(f"unknown version {version!r}: use v1.0-mini or v1.0-trainval")


class _Tables:
    """The 13 tables as lists of records, with deterministic tokens."""

    names = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
             "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.rows: dict[str, list[dict]] = {n: [] for n in self.names}

    def token(self, *parts: object) -> str:
        key = "/".join(str(p) for p in (self.seed, *parts))
        return hashlib.md5(key.encode()).hexdigest()

    def add(self, table: str, record: dict) -> dict:
        self.rows[table].append(record)
        return record

    def write(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        for name in self.names:
            with open(folder / f"{name}.json", "w") as f:
                json.dump(self.rows[name], f, indent=0)


def _quat_yaw(yaw: float) -> list[float]:
    return [round(float(np.cos(yaw / 2)), 9), 0.0, 0.0, round(float(np.sin(yaw / 2)), 9)]


def _r(values, digits: int = 4) -> list[float]:
    return [round(float(v), digits) for v in values]


def _attribute(category: str, parked: bool, sitting: bool, speed: float) -> str | None:
    if category.startswith("movable_object"):
        return None
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle.without_rider" if parked else "cycle.with_rider"
    if category.startswith("human"):
        if sitting:
            return "pedestrian.sitting_lying_down"
        return "pedestrian.moving" if speed > 0.3 else "pedestrian.standing"
    if parked:
        return "vehicle.parked"
    return "vehicle.moving" if speed > 0.5 else "vehicle.stopped"


def _static_tables(tables: _Tables) -> dict[str, str]:
    for name in CATEGORIES:
        tables.add("category", {"token": tables.token("category", name), "name": name,
                                "description": f"{name} (synthetic world)"})
    attr_tokens = {}
    for name in ATTRIBUTES:
        attr_tokens[name] = tables.token("attribute", name)
        tables.add("attribute", {"token": attr_tokens[name], "name": name, "description": name})
    for token, (level, upper) in VISIBILITY_LEVELS.items():
        tables.add("visibility", {"token": token, "level": level,
                                  "description": f"visibility of the object is at most {upper:.0%}"})
    tables.add("sensor", {"token": tables.token("sensor", "LIDAR_TOP"), "channel": "LIDAR_TOP",
                          "modality": "lidar"})
    return attr_tokens


def _write_map(dataroot: Path, tables: _Tables, location: str, log_tokens: list[str]) -> None:
    token = tables.token("map", location)
    filename = f"maps/{token}.png"
    (dataroot / "maps").mkdir(parents=True, exist_ok=True)
    mask = np.zeros((64, 64), dtype=np.uint8)
    mask[24:40, :] = 255  # a straight street
    Image.fromarray(mask).save(dataroot / filename)
    tables.add("map", {"token": token, "log_tokens": log_tokens, "category": "semantic_prior",
                       "filename": filename})


def _write_scene(dataroot: Path, tables: _Tables, index: int, name: str, layout: SceneLayout,
                 rng: np.random.Generator, n_samples: int, attr_tokens: dict[str, str],
                 tick: Callable[[int], None]) -> tuple[str, int, int, list[int]]:
    """Casts and writes every sweep of one scene; returns the log token and the counts."""
    street_yaw = float(rng.uniform(-np.pi, np.pi))
    offset = rng.uniform(300.0, 1500.0, size=2)
    cs, ss = np.cos(street_yaw), np.sin(street_yaw)

    def to_global(xy: np.ndarray) -> np.ndarray:
        return np.array([cs * xy[0] - ss * xy[1] + offset[0], ss * xy[0] + cs * xy[1] + offset[1]])

    location = LOCATIONS[index % len(LOCATIONS)]
    stamp = BASE_TIMESTAMP + index * 3_600_000_000
    logfile = f"n{8 + index % 8:03d}-2018-08-{1 + index % 28:02d}-{10 + index % 12:02d}-00-00-0400"
    log_token = tables.token("log", name)
    tables.add("log", {"token": log_token, "logfile": logfile, "vehicle": f"n{8 + index % 8:03d}",
                       "date_captured": f"2018-08-{1 + index % 28:02d}", "location": location})
    sensor_token = tables.token("sensor", "LIDAR_TOP")
    calib_token = tables.token("calibrated_sensor", name)
    tables.add("calibrated_sensor", {"token": calib_token, "sensor_token": sensor_token,
                                     "translation": list(LIDAR_TRANSLATION),
                                     "rotation": _quat_yaw(LIDAR_YAW), "camera_intrinsic": []})

    n_sweeps = LEAD_SWEEPS + SWEEPS_PER_KEYFRAME * (n_samples - 1) + 1
    keyframes = [LEAD_SWEEPS + SWEEPS_PER_KEYFRAME * k for k in range(n_samples)]
    sample_tokens = [tables.token("sample", name, k) for k in range(n_samples)]
    sd_tokens = [tables.token("sample_data", name, i) for i in range(n_sweeps)]
    jitter = rng.integers(-800, 800, size=n_sweeps)
    timestamps = [stamp + i * 1_000_000 // SWEEP_HZ + int(jitter[i]) for i in range(n_sweeps)]
    ann_chain: dict[int, list[dict]] = {}
    n_points = []

    for i in range(n_sweeps):
        t = (timestamps[i] - stamp) / 1e6
        ego = layout.ego_xy(t)
        sensor = np.array([ego[0] + LIDAR_TRANSLATION[0], ego[1] + LIDAR_TRANSLATION[1], LIDAR_TRANSLATION[2]])
        boxes, owner, materials = layout.cast_boxes(t)
        roof = [sensor[0], sensor[1], EGO_ROOF[2] - 0.15, EGO_ROOF[0], EGO_ROOF[1], 0.3, 0.0]
        boxes, owner, materials = np.vstack([boxes, roof]), np.append(owner, -1), np.append(materials, VEHICLE)
        trace = lidar.trace_sweep(sensor, LIDAR_YAW, float(rng.uniform(0, 2 * np.pi / lidar.N_AZIMUTH)), boxes)
        sweep = lidar.sweep_points(rng, trace, materials)
        key = i in keyframes
        k = keyframes.index(i) if key else min(max(0, (i - LEAD_SWEEPS + 4) // SWEEPS_PER_KEYFRAME), n_samples - 1)
        folder = "samples" if key else "sweeps"
        filename = f"{folder}/LIDAR_TOP/{logfile}__LIDAR_TOP__{timestamps[i]}.pcd.bin"
        sweep.points.tofile(dataroot / filename)
        n_points.append(len(sweep.points))
        pose_token = tables.token("ego_pose", name, i)
        tables.add("ego_pose", {"token": pose_token, "timestamp": timestamps[i],
                                "rotation": _quat_yaw(street_yaw),
                                "translation": _r([*to_global(ego), 0.0], 6)})
        tables.add("sample_data", {
            "token": sd_tokens[i], "sample_token": sample_tokens[k], "ego_pose_token": pose_token,
            "calibrated_sensor_token": calib_token, "timestamp": timestamps[i], "fileformat": "pcd",
            "is_key_frame": key, "height": 0, "width": 0, "filename": filename,
            "prev": sd_tokens[i - 1] if i > 0 else "", "next": sd_tokens[i + 1] if i + 1 < n_sweeps else "",
        })
        if key:
            tables.add("sample", {"token": sample_tokens[k], "timestamp": timestamps[i],
                                  "prev": sample_tokens[k - 1] if k > 0 else "",
                                  "next": sample_tokens[k + 1] if k + 1 < n_samples else "",
                                  "scene_token": tables.token("scene", name)})
            _annotate(tables, name, k, sample_tokens[k], layout, t, ego, boxes, owner, trace,
                      sweep, street_yaw, to_global, attr_tokens, ann_chain)
        tick(1)

    n_annotations = _link_instances(tables, name, layout, ann_chain)
    tables.add("scene", {"token": tables.token("scene", name), "log_token": log_token,
                         "nbr_samples": n_samples, "first_sample_token": sample_tokens[0],
                         "last_sample_token": sample_tokens[-1], "name": name,
                         "description": f"synthetic street, ego at {layout.ego_speed:.1f} m/s"})
    return log_token, n_sweeps, n_annotations, n_points


def _annotate(tables: _Tables, name: str, k: int, sample_token: str, layout: SceneLayout, t: float,
              ego: np.ndarray, boxes: np.ndarray, owner: np.ndarray, trace: lidar.RayTrace,
              sweep: lidar.LidarSweep, street_yaw: float, to_global, attr_tokens: dict[str, str],
              ann_chain: dict[int, list[dict]]) -> None:
    """Annotates the actors within range, each by the tight box of its parts; ``boxes`` is what
    was cast and ``owner`` the actor of each (-1 for the static structure)."""
    actor_boxes = layout.actor_boxes(t)
    near = np.flatnonzero(np.hypot(actor_boxes[:, 0] - ego[0], actor_boxes[:, 1] - ego[1]) < ANNOTATION_RANGE)
    if near.size == 0:
        return
    fractions = lidar.visible_fraction(trace, boxes, owner, near)
    hit_owner = owner[sweep.hit_box[sweep.hit_box >= 0]]
    counts = np.bincount(hit_owner[hit_owner >= 0], minlength=len(actor_boxes))
    for a, frac in zip(near, fractions, strict=True):
        actor = layout.actors[a]
        box = actor_boxes[a]
        speed = float(np.hypot(*actor.velocity(t)))
        attr = _attribute(actor.category, actor.parked, actor.sitting, speed)
        record = tables.add("sample_annotation", {
            "token": tables.token("sample_annotation", name, a, k), "sample_token": sample_token,
            "instance_token": tables.token("instance", name, a),
            "visibility_token": visibility_token(float(frac)),
            "attribute_tokens": [attr_tokens[attr]] if attr else [],
            "translation": _r([*to_global(box[:2]), box[2]]),
            "size": _r(box[3:6], 3),
            "rotation": _quat_yaw(float(box[6]) + street_yaw),
            "prev": "", "next": "",
            "num_lidar_pts": int(counts[a]), "num_radar_pts": 0,
        })
        ann_chain.setdefault(int(a), []).append(record)


def _link_instances(tables: _Tables, name: str, layout: SceneLayout, ann_chain: dict[int, list[dict]]) -> int:
    total = 0
    for a in sorted(ann_chain):
        chain = ann_chain[a]
        for prev, nxt in zip(chain[:-1], chain[1:], strict=True):
            prev["next"], nxt["prev"] = nxt["token"], prev["token"]
        tables.add("instance", {"token": tables.token("instance", name, a),
                                "category_token": tables.token("category", layout.actors[a].category),
                                "nbr_annotations": len(chain), "first_annotation_token": chain[0]["token"],
                                "last_annotation_token": chain[-1]["token"]})
        total += len(chain)
    return total


def simulate_dataset(dataroot: Path, version: str = "v1.0-mini", seed: int = 0,
                     n_scenes: int | None = None, duration: float = 20.0,
                     progress: Callable[[int], None] | None = None) -> SimulationSummary:
    """Simulate and write a whole nuScenes-format dataset; ``duration`` is seconds per scene."""
    if duration < 0.5:
        raise ValueError(f"--duration must be at least 0.5 s (one keyframe), got {duration}")
    names = scene_names(version, n_scenes)
    dataroot = Path(dataroot)
    for folder in ("samples/LIDAR_TOP", "sweeps/LIDAR_TOP", "maps"):
        (dataroot / folder).mkdir(parents=True, exist_ok=True)
    tables = _Tables(seed)
    attr_tokens = _static_tables(tables)
    n_samples = int(duration * SWEEP_HZ / SWEEPS_PER_KEYFRAME)
    lead = LEAD_SWEEPS / SWEEP_HZ
    tick = progress or (lambda n: None)
    logs_by_location: dict[str, list[str]] = {}
    sweeps = annotations = 0
    points: list[int] = []
    for index, (name, _split) in enumerate(names):
        rng = np.random.default_rng([seed, index])
        layout = build_scene(rng, lead + duration + 0.1)
        log_token, n_sweeps, n_ann, n_pts = _write_scene(dataroot, tables, index, name, layout, rng,
                                                         n_samples, attr_tokens, tick)
        logs_by_location.setdefault(LOCATIONS[index % len(LOCATIONS)], []).append(log_token)
        sweeps, annotations = sweeps + n_sweeps, annotations + n_ann
        points += n_pts
    for location in LOCATIONS:
        if location in logs_by_location:
            _write_map(dataroot, tables, location, logs_by_location[location])
    tables.write(dataroot / version)
    return SimulationSummary(dataroot, version, len(names), n_samples * len(names), sweeps, annotations,
                             float(np.mean(points)))


def sweeps_total(version: str, n_scenes: int | None, duration: float) -> int:
    """How many sweeps :func:`simulate_dataset` will cast (for a progress bar)."""
    n_samples = int(duration * SWEEP_HZ / SWEEPS_PER_KEYFRAME)
    return len(scene_names(version, n_scenes)) * (LEAD_SWEEPS + SWEEPS_PER_KEYFRAME * (n_samples - 1) + 1)


