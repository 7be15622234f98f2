"""The evaluation chain: a run's predictions on a store -> the result JSON -> its scores.

One function for the CLI and the ablations, so a run is always evaluated on the inputs it was
trained with (its config and sweeps, read from the run folder).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from wysiwyg.model.inference import predict_store
from wysiwyg.model.run import load_run
from wysiwyg.model.scoring import RESULT_FILE, Scores, VisibilityBreakdown, score_result
from wysiwyg.model.submission import result_json, write_result
from wysiwyg.pipeline.store import VisibilityStore


@dataclass(frozen=True)
class Evaluation:
    folder: Path  # the evaluation folder: result JSON, metrics, curves
    result: Path
    scores: Scores
    visibility: VisibilityBreakdown | None  # None when nothing was detected


def default_folder(run: Path, split: str) -> Path:
    return Path(run) / f"eval-{split}"


def evaluate_run(run_folder: Path, store_path: Path, out: Path | None = None, batch_size: int = 2,
                 device: str = "cpu", curves: bool = False) -> Evaluation:
    """Predicts every sample of the store with the run, writes and scores the result JSON."""
    run = load_run(run_folder)
    store = VisibilityStore.open(store_path)
    spec = store.spec
    detections = predict_store(run, store_path, batch_size, device)
    folder = Path(out or default_folder(run_folder, spec.split))
    path = write_result(folder / RESULT_FILE, result_json(store.index, detections))
    scores, breakdown = score_result(path, store.index, Path(spec.dataroot), spec.version, spec.split, curves)
    return Evaluation(folder, path, scores, breakdown)
