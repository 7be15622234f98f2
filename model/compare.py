"""Side-by-side report of evaluated runs: one table of mAP, NDS, per-class AP and the
per-visibility AP (paper Tables 2 and 3), and one picture of the same numbers.

Reads only what ``wysiwyg evaluate`` wrote (``metrics.json``, ``visibility.json``), so a
comparison never re-runs a model.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from wysiwyg.model.scoring import (  # noqa: E402
    METRICS_FILE,
    PAPER_COLUMNS,
    VISIBILITY_BINS,
    VISIBILITY_CLASSES,
    VISIBILITY_FILE,
    VISIBILITY_LEVELS,
    Scores,
    VisibilityBreakdown,
)


@dataclass(frozen=True)
class Evaluated:
    """One evaluation folder's numbers."""

    name: str
    metrics: Scores
    visibility: VisibilityBreakdown | None  # None where evaluate had nothing to score


def find_eval_folder(path: Path) -> Path:
    """An evaluation folder itself, or the single eval-* folder of a run folder."""
    path = Path(path)
    if (path / METRICS_FILE).exists():
        return path
    found = sorted(p for p in path.glob("eval-*") if (p / METRICS_FILE).exists())
    if len(found) == 1:
        return found[0]
    if not found:
        raise FileNotFoundError(f"{path} holds no metrics.json and no eval-*/metrics.json: "
                                f"run `wysiwyg evaluate --run {path} --store <val store>` first")
    raise FileNotFoundError(f"{path} holds several evaluations ({', '.join(p.name for p in found)}): "
                            "pass the one to compare")


def load_evaluated(path: Path, name: str | None = None) -> Evaluated:
    folder = find_eval_folder(path)
    visibility = folder / VISIBILITY_FILE
    run = folder.parent if folder.name.startswith("eval-") else folder
    return Evaluated(name or run.name, Scores.from_json(json.loads((folder / METRICS_FILE).read_text())),
                     VisibilityBreakdown.from_json(json.loads(visibility.read_text())) if visibility.exists() else None)


def _visibility_ap(run: Evaluated, name: str, level: str) -> float:
    if run.visibility is None or name not in run.visibility.classes:
        return float("nan")
    return run.visibility.classes[name][level].ap


def comparison_table(runs: list[Evaluated]) -> str:
    """Markdown: one row per run (overall and per class), then per visibility level; AP in %."""
    short = {"construction_vehicle": "c. veh.", "traffic_cone": "cone", "motorcycle": "motorc.", "pedestrian": "ped."}
    header = ["run", "mAP", "NDS", "mAOE"] + [short.get(c, c) for c in PAPER_COLUMNS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for run in runs:
        m = run.metrics
        cells = [run.name, f"{100 * m.mean_ap:.1f}", f"{100 * m.nd_score:.1f}", f"{m.tp_errors['orient_err']:.2f}"]
        cells += [f"{100 * m.class_ap[c]:.1f}" for c in PAPER_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    classes = [c for c in VISIBILITY_CLASSES if any(r.visibility and c in r.visibility.classes for r in runs)]
    if classes:
        lines += ["", "| run | class | " + " | ".join(VISIBILITY_BINS) + " |",
                  "|---|---|" + "---|" * len(VISIBILITY_BINS)]
        for name in classes:
            for run in runs:
                aps = [f"{100 * _visibility_ap(run, name, lv):.1f}" for lv in VISIBILITY_LEVELS]
                lines.append(f"| {run.name} | {name} | " + " | ".join(aps) + " |")
        first = next(r for r in runs if r.visibility)
        for name in classes:
            shares = first.visibility.classes[name]
            lines.append(f"| share of the ground truth | {name} | "
                         + " | ".join(f"{100 * shares[lv].share:.1f}%" for lv in VISIBILITY_LEVELS) + " |")
    return "\n".join(lines)


def comparison_figure(runs: list[Evaluated], path: Path) -> Path:
    """Grouped bars: AP per class, and car / pedestrian AP per visibility level, one colour a run."""
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2), gridspec_kw={"width_ratios": [3, 1.2, 1.2]})
    width = 0.8 / len(runs)
    x = np.arange(len(PAPER_COLUMNS))
    for k, run in enumerate(runs):
        m = run.metrics
        axes[0].bar(x + k * width, [m.class_ap[c] for c in PAPER_COLUMNS], width,
                    label=f"{run.name} (mAP {100 * m.mean_ap:.1f}, NDS {100 * m.nd_score:.1f})")
    axes[0].set_xticks(x + width * (len(runs) - 1) / 2, PAPER_COLUMNS, rotation=30, ha="right")
    axes[0].set_ylabel("AP")
    axes[0].set_title("AP per class")
    axes[0].legend(fontsize=8)
    for ax, name in zip(axes[1:], VISIBILITY_CLASSES, strict=True):
        xs = np.arange(len(VISIBILITY_LEVELS))
        for k, run in enumerate(runs):
            ax.bar(xs + k * width, [_visibility_ap(run, name, lv) for lv in VISIBILITY_LEVELS], width, label=run.name)
        ax.set_xticks(xs + width * (len(runs) - 1) / 2, VISIBILITY_BINS, rotation=30, ha="right")
        ax.set_title(f"{name} AP per visibility level")
    for ax in axes:
        ax.set_ylim(0, 1)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
