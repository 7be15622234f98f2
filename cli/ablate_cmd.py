"""``wysiwyg ablate``: paper Table 4 on a given dataset and config."""

from __future__ import annotations

from pathlib import Path

import click
from wysiwyg.cli.common import config_option, resolve_config


@click.command()
@config_option
@click.option("--train-store", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True,
              help="Store of the train split (with the object database).")
@click.option("--val-store", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True,
              help="Store of the split to evaluate on.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("runs/ablate"),
              show_default=True, help="One run folder per row; finished rows are not run again.")
@click.option("--rows", default="abcdefghijk", show_default=True, help="Which rows of Table 4 to run.")
@click.option("--epochs", type=click.IntRange(1), default=None, help="Epochs per row (default: the config's).")
@click.option("--batch-size", type=click.IntRange(1), default=None, help="Samples per step (default: the config's).")
@click.option("--samples", "limit", type=click.IntRange(1), default=None, help="Train on the first N samples only.")
def ablate(config_name: str, train_store: Path, val_store: Path, out: Path, rows: str, epochs: int | None,
           batch_size: int | None, limit: int | None) -> None:
    """Train and evaluate the configurations of paper Table 4 and print them beside the paper's mAP.

    Example: wysiwyg ablate --config tiny --train-store cache/v1.0-mini-mini_train-tiny.zarr
    --val-store cache/v1.0-mini-mini_val-tiny.zarr --rows ajk --epochs 2
    """
    from wysiwyg.model.ablate import TABLE4, ablation_table, run_ablation

    cfg = resolve_config(config_name)
    unknown = set(rows) - {r.key for r in TABLE4}
    if unknown:
        raise click.BadParameter(f"unknown rows {sorted(unknown)}; rows are a to k", param_hint="--rows")
    chosen = tuple(r for r in TABLE4 if r.key in rows)
    results = run_ablation(cfg, train_store, val_store, out, chosen, epochs or cfg.train.epochs,
                           batch_size or cfg.train.batch_size, limit,
                           on_row=lambda r: click.echo(f"row ({r.row.key}): mAP {r.mean_ap:.4f}, NDS {r.nd_score:.4f}"))
    table = ablation_table(results)
    (out / "table4.txt").write_text(table + "\n")
    click.echo(table)
