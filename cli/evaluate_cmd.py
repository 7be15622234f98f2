"""``wysiwyg evaluate``: predict a split with a trained run and score it with the official devkit."""

from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.option("--run", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True,
              help="Training run folder (config.json, checkpoint_last.pt).")
@click.option("--store", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True,
              help="Visibility store of the split to evaluate (from `wysiwyg preprocess --split val`).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where the result JSON, metrics and curves go (default <run>/eval-<split>).")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True, help="Where to run.")
@click.option("--batch-size", type=click.IntRange(1), default=2, show_default=True, help="Samples per forward pass.")
@click.option("--curves/--no-curves", default=True, show_default=True,
              help="Save the devkit's PR-curve and per-class pictures beside the numbers.")
def evaluate(run: Path, store: Path, out: Path | None, device: str, batch_size: int, curves: bool) -> None:
    """Write the nuScenes result JSON of a split and print mAP, NDS and the per-class table.

    Example: wysiwyg evaluate --run runs/demo --store cache/v1.0-mini-mini_val-tiny.zarr
    """
    from wysiwyg.model.evaluate import (
        METRICS_FILE,
        RESULT_FILE,
        load_run,
        metrics_table,
        predict_store,
        result_json,
        score_result,
        visibility_table,
        write_result,
    )
    from wysiwyg.pipeline.store import StoreError, VisibilityStore

    try:
        vis = VisibilityStore.open(store)
        cfg, model = load_run(run)
        detections = predict_store(model, cfg, store, batch_size, device)
    except (StoreError, FileNotFoundError) as err:
        raise click.ClickException(str(err)) from err
    spec = vis.spec
    out = Path(out or Path(run) / f"eval-{spec.split}")
    path = write_result(out / RESULT_FILE, result_json(vis.index, detections))
    metrics, breakdown = score_result(path, vis.index, Path(spec.dataroot), spec.version, spec.split, curves)
    click.echo(metrics_table(metrics))
    if breakdown is not None:
        click.echo("\nper visibility level (paper Table 3):\n" + visibility_table(breakdown))
    if "note" in metrics:
        click.echo(f"note: {metrics['note']}")
    click.echo(f"result JSON: {path}\nmetrics: {out / METRICS_FILE}"
               + (f"\ncurves: {out / 'plots'}" if curves and "note" not in metrics else ""))
