"""``wysiwyg evaluate``: predict a split with a trained run and score it with the official devkit."""

from __future__ import annotations

from pathlib import Path

import click
from wysiwyg.cli.common import device_option, resolve_device


@click.command()
@click.option("--run", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True,
              help="Training run folder (config.json, checkpoint_last.pt); the run's config and sweeps are used.")
@click.option("--store", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True,
              help="Visibility store of the split to evaluate (from `wysiwyg preprocess --split val`).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where the result JSON, metrics and curves go (default <run>/eval-<split>).")
@device_option
@click.option("--batch-size", type=click.IntRange(1), default=2, show_default=True, help="Samples per forward pass.")
@click.option("--curves/--no-curves", default=True, show_default=True,
              help="Save the devkit's PR-curve and per-class pictures beside the numbers.")
def evaluate(run: Path, store: Path, out: Path | None, device: str, batch_size: int, curves: bool) -> None:
    """Write the nuScenes result JSON of a split and print mAP, NDS and the per-class table.

    Example: wysiwyg evaluate --run runs/demo --store cache/v1.0-mini-mini_val-tiny.zarr
    """
    from wysiwyg.model.evaluate import evaluate_run
    from wysiwyg.model.run import RunError
    from wysiwyg.model.scoring import METRICS_FILE, metrics_table, visibility_table
    from wysiwyg.pipeline.store import StoreError

    try:
        ev = evaluate_run(run, store, out, batch_size, resolve_device(device), curves)
    except (StoreError, RunError) as err:
        raise click.ClickException(str(err)) from err
    click.echo(metrics_table(ev.scores))
    if ev.visibility is not None:
        click.echo("\nper visibility level (paper Table 3):\n" + visibility_table(ev.visibility))
    if not ev.scores.scored:
        click.echo("note: no detections above the score threshold")
    click.echo(f"result JSON: {ev.result}\nmetrics: {ev.folder / METRICS_FILE}"
               + (f"\ncurves: {ev.folder / 'plots'}" if curves and ev.scores.scored else ""))
