"""nuScenes tables -> per-sample records, built once on the client with the official devkit.

Each sample has its keyframe and up to ``n_sweeps`` previous LIDAR_TOP sweeps (following
``sample_data.prev``, across previous keyframes), each with one 4x4 sweep-lidar -> keyframe-lidar
transform and its time lag, and the annotations in the keyframe lidar frame. The index is stored
with the volumes, so training needs no devkit pass over the tables.

Box layout (used everywhere): centre x, y, z (m), size w, l, h (m), yaw (rad, about z, 0 along
+x of the keyframe lidar frame); velocity vx, vy (m/s, NaN where the devkit has none).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from wysiwyg.pipeline.classes import DETECTION_CLASSES

VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
SPLIT_ALIASES = {"v1.0-mini": {"train": "mini_train", "val": "mini_val"}}


class DatasetError(ValueError):
    """A dataroot, version or split that cannot be used; the message says how to fix it."""


def find_version(dataroot: Path, version: str | None = None) -> str:
    """The version to read: the one asked for, else the one the dataroot holds (mini first)."""
    dataroot = Path(dataroot)
    if version is not None:
        if not (dataroot / version).is_dir():
            raise DatasetError(f"{dataroot / version} does not exist: check --dataroot and --version")
        return version
    for candidate in VERSIONS:
        if (dataroot / candidate).is_dir():
            return candidate
    raise DatasetError(
        f"{dataroot} holds no nuScenes tables ({', '.join(VERSIONS)}): point --dataroot at a nuScenes "
        f"folder, or make the synthetic set with: wysiwyg simulate --dataroot {dataroot}"
    )


def split_scenes(version: str, split: str) -> tuple[str, list[str]]:
    """The devkit's split name for the version (train -> mini_train on v1.0-mini) and its scenes."""
    from nuscenes.utils.splits import create_splits_scenes

    name = SPLIT_ALIASES.get(version, {}).get(split, split)
    splits = create_splits_scenes()
    if name not in splits:
        raise DatasetError(f"unknown split {split!r}; use train, val or one of {sorted(splits)}")
    return name, list(splits[name])


@dataclass(frozen=True)
class Boxes:
    """Annotations of one sample in the keyframe lidar frame, one row per box."""

    box: np.ndarray  # (K, 7) float64: x, y, z, w, l, h, yaw
    velocity: np.ndarray  # (K, 2) float64: vx, vy (NaN: unknown)
    label: np.ndarray  # (K,) int64: index into DETECTION_CLASSES
    num_points: np.ndarray  # (K,) int64: num_lidar_pts
    visibility: np.ndarray  # (K,) int64: visibility token 1..4
    attribute: np.ndarray  # (K,) str ('' for none); ASCII bytes as a store loads it (see as_text)
    token: np.ndarray  # (K,) str: sample_annotation token; ASCII bytes as a store loads it

    def __len__(self) -> int:
        return int(self.box.shape[0])


@dataclass(frozen=True)
class SampleIndex:
    """Every sample of a split, in scene order: what the preprocess and training stages read."""

    token: np.ndarray  # (N,) str
    scene: np.ndarray  # (N,) str
    timestamp: np.ndarray  # (N,) int64, microseconds
    lidar_to_ego: np.ndarray  # (N, 4, 4)
    ego_to_global: np.ndarray  # (N, 4, 4)
    sweep_count: np.ndarray  # (N,) int64: keyframe + previous sweeps found
    sweep_path: np.ndarray  # (N, S) str, relative to the dataroot, keyframe first ('' padding); ASCII
    # bytes as a store loads it: a quarter of numpy's 4-byte characters, for an index held in every loader process
    sweep_transform: np.ndarray  # (N, S, 4, 4): sweep lidar -> keyframe lidar
    sweep_dt: np.ndarray  # (N, S) float64, seconds, t_keyframe - t_sweep
    box_offsets: np.ndarray  # (N + 1,) int64: rows of sample i are box_offsets[i]:box_offsets[i+1]
    boxes_all: Boxes

    def __len__(self) -> int:
        return int(self.token.shape[0])

    def boxes(self, i: int) -> Boxes:
        a, b = int(self.box_offsets[i]), int(self.box_offsets[i + 1])
        return Boxes(*(getattr(self.boxes_all, f)[a:b] for f in Boxes.__dataclass_fields__))

    def find(self, token_or_prefix: str) -> int:
        """Index of the sample with this token or unique token prefix."""
        hits = [i for i, t in enumerate(self.token) if str(t).startswith(token_or_prefix)]
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise KeyError(f"token prefix {token_or_prefix!r} matches {len(hits)} samples; give more characters")
        near = sorted(self.token, key=lambda t: _mismatch(str(t), token_or_prefix))[:3]
        raise KeyError(f"no sample {token_or_prefix!r} in this store; nearest tokens: {', '.join(near)}")


def as_text(value) -> str:
    """A string of the index, held as str or as ASCII bytes."""
    return value.decode("ascii") if isinstance(value, bytes) else str(value)


def _mismatch(token: str, query: str) -> int:
    common = 0
    for a, b in zip(token, query, strict=False):
        if a != b:
            break
        common += 1
    return -common


def _matrix(translation, rotation) -> np.ndarray:
    from pyquaternion import Quaternion

    m = np.eye(4)
    m[:3, :3] = Quaternion(rotation).rotation_matrix
    m[:3, 3] = translation
    return m


def _lidar_boxes(nusc, sample: dict, cs: dict, pose: dict) -> list[tuple[dict, np.ndarray, np.ndarray, float]]:
    """(annotation, centre, size, yaw) of each annotation of a sample, in its keyframe lidar frame:
    the devkit's ``get_sample_data`` steps (translate, rotate by the inverse pose, the same for the
    sensor), operation for operation, so the floats are its floats; the inverse rotations are made
    once a sample rather than twice a box (nine tenths of the devkit's time here)."""
    from pyquaternion import Quaternion

    pose_inverse, sensor_inverse = Quaternion(pose["rotation"]).inverse, Quaternion(cs["rotation"]).inverse
    pose_matrix, sensor_matrix = pose_inverse.rotation_matrix, sensor_inverse.rotation_matrix
    out = []
    for token in sample["anns"]:
        ann = nusc.get("sample_annotation", token)
        centre = np.array(ann["translation"])
        centre += -np.array(pose["translation"])
        centre = np.dot(pose_matrix, centre)
        centre += -np.array(cs["translation"])
        centre = np.dot(sensor_matrix, centre)
        orientation = sensor_inverse * (pose_inverse * Quaternion(ann["rotation"]))
        out.append((ann, centre, np.array(ann["size"]), orientation.yaw_pitch_roll[0]))
    return out


def build_index(nusc, split: str, n_sweeps: int) -> SampleIndex:
    """Walks the split's scenes with a loaded ``NuScenes`` and collects every sample."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    _, scene_names = split_scenes(nusc.version, split)
    wanted = set(scene_names)
    scenes = [s for s in nusc.scene if s["name"] in wanted]
    if not scenes:
        raise DatasetError(f"split {split!r} has no scenes in {nusc.dataroot}/{nusc.version}")
    rows: dict[str, list] = {k: [] for k in ("token", "scene", "timestamp", "lidar_to_ego", "ego_to_global",
                                              "sweep_count", "sweep_path", "sweep_transform", "sweep_dt")}
    box_rows: dict[str, list] = {k: [] for k in Boxes.__dataclass_fields__}
    offsets = [0]
    n_slots = n_sweeps + 1
    matrices: dict[str, np.ndarray] = {}  # per pose or sensor token: a sweep's pose serves several samples

    def matrix(record: dict) -> np.ndarray:
        if record["token"] not in matrices:
            matrices[record["token"]] = _matrix(record["translation"], record["rotation"])
        return matrices[record["token"]]

    for scene in scenes:
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            lidar_to_ego, ego_to_global = matrix(cs), matrix(pose)
            keyframe_from_global = np.linalg.inv(ego_to_global @ lidar_to_ego)
            paths, transforms, dts = [""] * n_slots, np.tile(np.eye(4), (n_slots, 1, 1)), np.zeros(n_slots)
            current, count = sd, 0
            while current is not None and count < n_slots:
                c_cs = nusc.get("calibrated_sensor", current["calibrated_sensor_token"])
                c_pose = nusc.get("ego_pose", current["ego_pose_token"])
                transforms[count] = keyframe_from_global @ matrix(c_pose) @ matrix(c_cs)
                paths[count] = current["filename"]
                dts[count] = (sd["timestamp"] - current["timestamp"]) / 1e6
                count += 1
                current = nusc.get("sample_data", current["prev"]) if current["prev"] else None
            for key, value in (("token", token), ("scene", scene["name"]), ("timestamp", sample["timestamp"]),
                               ("lidar_to_ego", lidar_to_ego), ("ego_to_global", ego_to_global),
                               ("sweep_count", count), ("sweep_path", paths), ("sweep_transform", transforms),
                               ("sweep_dt", dts)):
                rows[key].append(value)
            for ann, centre, size, yaw in _lidar_boxes(nusc, sample, cs, pose):
                name = category_to_detection_name(ann["category_name"])
                if name is None:
                    continue
                velocity = keyframe_from_global[:3, :3] @ nusc.box_velocity(ann["token"])
                attr = nusc.get("attribute", ann["attribute_tokens"][0])["name"] if ann["attribute_tokens"] else ""
                w, l, h = size
                box_rows["box"].append([*centre, w, l, h, yaw])
                box_rows["velocity"].append(velocity[:2])
                box_rows["label"].append(DETECTION_CLASSES.index(name))
                box_rows["num_points"].append(ann["num_lidar_pts"])
                box_rows["visibility"].append(int(ann["visibility_token"]))
                box_rows["attribute"].append(attr)
                box_rows["token"].append(ann["token"])
            offsets.append(len(box_rows["token"]))
            token = sample["next"]
    boxes_all = Boxes(
        box=np.asarray(box_rows["box"], np.float64).reshape(-1, 7),
        velocity=np.asarray(box_rows["velocity"], np.float64).reshape(-1, 2),
        label=np.asarray(box_rows["label"], np.int64),
        num_points=np.asarray(box_rows["num_points"], np.int64),
        visibility=np.asarray(box_rows["visibility"], np.int64),
        attribute=np.asarray(box_rows["attribute"], dtype=object).astype(str),
        token=np.asarray(box_rows["token"], dtype=object).astype(str),
    )
    return SampleIndex(
        token=np.asarray(rows["token"]).astype(str), scene=np.asarray(rows["scene"]).astype(str),
        timestamp=np.asarray(rows["timestamp"], np.int64),
        lidar_to_ego=np.asarray(rows["lidar_to_ego"]), ego_to_global=np.asarray(rows["ego_to_global"]),
        sweep_count=np.asarray(rows["sweep_count"], np.int64),
        sweep_path=np.asarray(rows["sweep_path"]).astype(str),
        sweep_transform=np.asarray(rows["sweep_transform"]), sweep_dt=np.asarray(rows["sweep_dt"]),
        box_offsets=np.asarray(offsets, np.int64), boxes_all=boxes_all,
    )


TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")  # all 13 the devkit loads


def check_tables(dataroot: Path, version: str) -> None:
    """Refuses a version folder without every table, or whose map.json names missing pictures,
    before the devkit is asked to load it (its own errors do not say what to fetch)."""
    import json

    folder = Path(dataroot) / version
    missing = [t for t in TABLES if not (folder / f"{t}.json").exists()]
    if missing:
        raise DatasetError(
            f"{folder} lacks {', '.join(f'{t}.json' for t in missing)}: the devkit needs all {len(TABLES)} tables. "
            f"Unpack the metadata archive ({version}_meta.tgz for v1.0-trainval, v1.0-mini.tgz for the mini set) "
            f"from nuscenes.org/download into {dataroot}, or make the synthetic set with `wysiwyg simulate "
            f"--dataroot {dataroot}`")
    maps = [m["filename"] for m in json.loads((folder / "map.json").read_text())]
    absent = [m for m in maps if not (Path(dataroot) / m).exists()]
    if absent:
        raise DatasetError(f"{folder}/map.json names {len(absent)} map pictures missing under {dataroot} (first: "
                           f"{absent[0]}); the devkit opens them all: unpack the map expansion or the maps/ folder "
                           "of the nuScenes download there")


def missing_sweeps(index: SampleIndex, dataroot: Path) -> list[tuple[int, str]]:
    """(sample, file) of every sweep file the index needs that is not under the dataroot."""
    return [(i, as_text(p)) for i in range(len(index)) for p in index.sweep_path[i, :int(index.sweep_count[i])]
            if not (Path(dataroot) / p).exists()]


def load_index(dataroot: Path, version: str | None, split: str, n_sweeps: int) -> tuple[str, str, SampleIndex]:
    """Loads the tables with the devkit and indexes a split: (version, devkit split name, index)."""
    from nuscenes import NuScenes

    version = find_version(dataroot, version)
    split_name, _ = split_scenes(version, split)
    check_tables(dataroot, version)
    try:
        nusc = NuScenes(version, str(dataroot), verbose=False)
    except (FileNotFoundError, AssertionError, KeyError) as err:
        raise DatasetError(f"the devkit cannot load {dataroot}/{version}: {err}") from err
    return version, split_name, build_index(nusc, split_name, n_sweeps)
