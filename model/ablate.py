"""Paper Table 4 on a given dataset: train and evaluate each configuration, one table beside the paper's.

Each row is (fusion, object augmentation, temporal aggregation); multi-frame uses the store's
sweeps and the temporal volume, single-frame the keyframe and the instantaneous volume.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from wysiwyg.model.evaluate import evaluate_run
from wysiwyg.model.train import TrainOptions, train
from wysiwyg.pipeline.config import Config


@dataclass(frozen=True)
class Row:
    key: str
    fusion: str  # early | late | none | only
    augment: str  # none | naive | culling | drilling
    multi_frame: bool
    paper_map: float  # nuScenes val mAP, %, paper Table 4


TABLE4 = (
    Row("a", "early", "drilling", True, 35.4), Row("b", "late", "drilling", True, 34.0),
    Row("c", "late", "culling", True, 32.9), Row("d", "late", "naive", True, 33.5),
    Row("e", "late", "none", True, 31.3), Row("f", "late", "none", False, 21.9),
    Row("g", "none", "none", False, 20.5), Row("h", "only", "none", False, 16.6),
    Row("i", "none", "naive", False, 24.0), Row("j", "none", "none", True, 29.1),
    Row("k", "none", "naive", True, 31.5),
)


@dataclass(frozen=True)
class RowResult:
    row: Row
    mean_ap: float
    nd_score: float


def run_ablation(cfg: Config, train_store: Path, val_store: Path, out: Path, rows: tuple[Row, ...], epochs: int,
                 batch_size: int, limit: int | None = None, on_row: Callable[[RowResult], None] | None = None
                 ) -> list[RowResult]:
    """Trains and evaluates every row into out/<key>; resumes rows already finished."""
    results = []
    for row in rows:
        run = Path(out) / row.key
        done = run / "metrics_summary.json"
        if done.exists():
            summary = json.loads(done.read_text())
        else:
            row_cfg = dataclasses.replace(cfg, detector=dataclasses.replace(cfg.detector, fusion=row.fusion),
                                          augment=dataclasses.replace(cfg.augment, mode=row.augment))
            sweeps = None if row.multi_frame else 0
            train(row_cfg, TrainOptions(train_store, run, epochs, batch_size, limit=limit, sweeps=sweeps, resume=True))
            # the evaluation folder `wysiwyg evaluate` writes, so `wysiwyg compare` reads the rows too
            scores = evaluate_run(run, val_store).scores
            summary = {"mean_ap": scores.mean_ap, "nd_score": scores.nd_score}
            done.write_text(json.dumps(summary))
        result = RowResult(row, summary["mean_ap"], summary["nd_score"])
        results.append(result)
        if on_row:
            on_row(result)
    return results


def ablation_table(results: list[RowResult]) -> str:
    names = {"early": "Early", "late": "Late", "none": "No V", "only": "Only V"}
    lines = [f"{'':<4}{'fusion':<8}{'OA':<10}{'TA':<14}{'mAP %':>8}{'NDS %':>8}{'paper mAP %':>13}"]
    for r in results:
        lines.append(f"({r.row.key}) {names[r.row.fusion]:<8}{r.row.augment if r.row.augment != 'none' else 'N/A':<10}"
                     f"{'Multi-frame' if r.row.multi_frame else 'Single-frame':<14}{100 * r.mean_ap:>8.1f}"
                     f"{100 * r.nd_score:>8.1f}{r.row.paper_map:>13.1f}")
    return "\n".join(lines)
