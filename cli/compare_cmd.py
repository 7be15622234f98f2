"""``wysiwyg compare``: evaluated runs side by side, as a table and a picture."""

from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.argument("runs", nargs=-1, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--name", "names", multiple=True,
              help="Label of each run in the table, in order (default: the run folder's name).")
@click.option("--row", "rows", multiple=True, metavar="NAME=RUN[,RUN...]",
              help="A row of several runs of one configuration (seeds): mean and std over them, and "
              "paired differences against the first row, seed by seed. Repeat for each row.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=Path("outputs/compare.png"),
              show_default=True, help="The picture; the table is written beside it as .md.")
def compare(runs: tuple[Path, ...], names: tuple[str, ...], rows: tuple[str, ...], out: Path) -> None:
    """Print mAP, NDS, per-class AP and the per-visibility AP of evaluated runs side by side.

    RUNS are run folders (each with one eval-* folder from `wysiwyg evaluate`) or evaluation
    folders, one row each; --row gathers seeds into one row. Example: wysiwyg compare
    runs/result/two-stream runs/result/vanilla, or wysiwyg compare --row a=runs/a0,runs/a1,runs/a2
    --row k=runs/k0,runs/k1,runs/k2
    """
    from wysiwyg.model.compare import Row, comparison_figure, comparison_table, load_evaluated

    if names and len(names) != len(runs):
        raise click.UsageError(f"{len(names)} --name for {len(runs)} runs: give one per run or none")
    if not runs and not rows:
        raise click.UsageError("give run folders, or --row NAME=RUN,RUN,... for rows of seeds")
    try:
        table_rows = [Row(e.name, [e]) for e in
                      (load_evaluated(r, n) for r, n in zip(runs, names or [None] * len(runs), strict=True))]
        for spec in rows:
            name, sep, paths = spec.partition("=")
            if not sep or not name or not paths:
                raise click.BadParameter(f"{spec!r} is not NAME=RUN[,RUN...]", param_hint="--row")
            table_rows.append(Row(name, [load_evaluated(Path(p)) for p in paths.split(",") if p]))
    except FileNotFoundError as err:
        raise click.ClickException(str(err)) from err
    table = comparison_table(table_rows)
    click.echo(table)
    picture = comparison_figure(table_rows, out)
    out.with_suffix(".md").write_text(table + "\n")
    click.echo(f"\npicture: {picture}\ntable: {out.with_suffix('.md')}")
