"""``wysiwyg compare``: evaluated runs side by side, as a table and a picture."""

from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.argument("runs", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--name", "names", multiple=True,
              help="Label of each run in the table, in order (default: the run folder's name).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=Path("outputs/compare.png"),
              show_default=True, help="The picture; the table is written beside it as .md.")
def compare(runs: tuple[Path, ...], names: tuple[str, ...], out: Path) -> None:
    """Print mAP, NDS, per-class AP and the per-visibility AP of evaluated runs side by side.

    RUNS are run folders (each with one eval-* folder from `wysiwyg evaluate`) or evaluation
    folders. Example: wysiwyg compare runs/result/two-stream runs/result/vanilla
    """
    from wysiwyg.model.compare import comparison_figure, comparison_table, load_evaluated

    if names and len(names) != len(runs):
        raise click.UsageError(f"{len(names)} --name for {len(runs)} runs: give one per run or none")
    try:
        evaluated = [load_evaluated(r, n) for r, n in zip(runs, names or [None] * len(runs), strict=True)]
    except FileNotFoundError as err:
        raise click.ClickException(str(err)) from err
    table = comparison_table(evaluated)
    click.echo(table)
    picture = comparison_figure(evaluated, out)
    out.with_suffix(".md").write_text(table + "\n")
    click.echo(f"\npicture: {picture}\ntable: {out.with_suffix('.md')}")
