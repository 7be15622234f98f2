"""A training run folder: what it was trained with, and its checkpoints. The one reader of both.

A run folder holds ``config.json`` (:class:`RunSettings`: the config tree, fusion and object
augmentation inside it, the sweeps the inputs span, the store and the schedule's length),
``metrics.jsonl``, ``checkpoint_last.pt`` and ``checkpoint_epoch<N>.pt``. Every command that
uses a run (train --resume, evaluate, ablate, inspect) reads it through :func:`load_run`.

Checkpoints hold only tensors and plain values and are read with ``weights_only=True``: opening
a downloaded run cannot execute code.
"""

from __future__ import annotations

import json
import os
import pickle
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from wysiwyg.model.network import TwoStreamPointPillars
from wysiwyg.pipeline.config import Config, ConfigError, config_from_dict

SETTINGS_FILE = "config.json"
LAST_CHECKPOINT = "checkpoint_last.pt"
METRICS_LOG = "metrics.jsonl"
RUN_FORMAT = 2


class RunError(ValueError):
    """A folder that is not a usable run; the message says what it lacks and how to make one."""


@dataclass(frozen=True)
class RunSettings:
    """Everything a run was trained with that its use depends on."""

    config: Config  # grid, detector (fusion), augment (mode), train
    sweeps: int  # previous sweeps in the inputs: 0 single-frame (keyframe, instantaneous volume)
    store: str  # the train store
    epochs: int
    batch_size: int
    exact: bool = False  # augmentation by the full recompute
    limit: int | None = None  # trained on the first samples only
    steps: int | None = None  # the schedule's length in steps, when set instead of by epochs

    @property
    def fusion(self) -> str:
        return self.config.detector.fusion

    @property
    def augment(self) -> str:
        return self.config.augment.mode

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["config"] = self.config.as_dict()
        return {"format": RUN_FORMAT, **out}

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str) -> RunSettings:
        if data.get("format") != RUN_FORMAT:
            raise RunError(f"{source} is a run of format {data.get('format', 1)}; this version reads format "
                           f"{RUN_FORMAT}: train it again with `wysiwyg train`")
        try:
            cfg = config_from_dict(data["config"], source=source, name=data["config"]["name"])
            return cls(cfg, int(data["sweeps"]), str(data["store"]), int(data["epochs"]), int(data["batch_size"]),
                       bool(data.get("exact", False)), data.get("limit"), data.get("steps"))
        except (KeyError, TypeError, ConfigError) as err:
            raise RunError(f"{source} is not a run's settings file ({err}); train the run again") from err

    def differences(self, other: RunSettings) -> list[str]:
        """The fields on which two runs' settings differ (the config section by section)."""
        diff = [f"config [{name}]" for name in ("grid", "sweeps", "logodds", "detector", "augment", "train")
                if getattr(self.config, name) != getattr(other.config, name)]
        return diff + [name for name in ("sweeps", "epochs", "batch_size", "exact", "limit", "steps")
                       if getattr(self, name) != getattr(other, name)]


def build_model(cfg: Config) -> TwoStreamPointPillars:
    return TwoStreamPointPillars(cfg.grid, cfg.detector)


def write_settings(folder: Path, settings: RunSettings) -> None:
    _atomic_write(Path(folder) / SETTINGS_FILE, json.dumps(settings.as_dict(), indent=2).encode())


def _not_a_run(folder: Path, lacks: list[str]) -> RunError:
    return RunError(f"{folder} is not a training run: it lacks {' and '.join(lacks)}; make one with "
                    f"`wysiwyg train --store <train store> --out {folder}`")


def read_settings(folder: Path) -> RunSettings:
    path = Path(folder) / SETTINGS_FILE
    if not path.exists():
        raise _not_a_run(folder, [f"{SETTINGS_FILE} (what it was trained with)"])
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise RunError(f"{path} is not valid JSON ({err}); train the run again") from err
    return RunSettings.from_dict(data, str(path))


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Writes a checkpoint atomically (a kill leaves the previous one whole)."""
    tmp = Path(path).with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> dict[str, Any]:
    """A checkpoint's tensors and plain values; refuses one that carries pickled objects."""
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as err:
        raise RunError(f"{path} holds pickled Python objects besides tensors and plain values; it is not "
                       "loaded, since unpickling them could run code. Checkpoints written by `wysiwyg train` "
                       "hold none: use one of those") from err


@dataclass(frozen=True)
class Run:
    """A finished or stopped run: its folder, settings and last checkpoint."""

    folder: Path
    settings: RunSettings

    @property
    def checkpoint(self) -> Path:
        return self.folder / LAST_CHECKPOINT

    def model(self, device: torch.device | str = "cpu") -> TwoStreamPointPillars:
        """The detector with the run's last weights, on ``device``."""
        model = build_model(self.settings.config)
        model.load_state_dict(load_checkpoint(self.checkpoint)["model"])
        return model.to(device)


def load_run(folder: Path) -> Run:
    """The run in ``folder``; refuses a folder that is not one, saying what it lacks."""
    folder = Path(folder)
    lacks = []
    if not (folder / SETTINGS_FILE).exists():
        lacks.append(f"{SETTINGS_FILE} (what it was trained with)")
    if not (folder / LAST_CHECKPOINT).exists():
        lacks.append(f"{LAST_CHECKPOINT} (its weights)")
    if lacks:
        raise _not_a_run(folder, lacks)
    return Run(folder, read_settings(folder))
