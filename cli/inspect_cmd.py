"""``wysiwyg inspect TOKEN``: pictures of one cached sample."""

from __future__ import annotations

from pathlib import Path

import click


def _stores_holding(token: str, root: Path) -> list[Path]:
    from wysiwyg.pipeline.store import VisibilityStore

    found = []
    for path in sorted(root.glob("*.zarr")):
        try:
            if any(str(t).startswith(token) for t in VisibilityStore.open(path).index.token):
                found.append(path)
        except (ValueError, KeyError, OSError):
            continue
    return found


@click.command(name="inspect")
@click.argument("token", required=False)
@click.option("--store", type=click.Path(path_type=Path), default=None,
              help="Store to read (default: the store under cache/ that holds the token).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder for the pictures (default inspect/<token>/).")
@click.option("--z", type=float, default=None,
              help="Height of the xy-slice in metres, lidar frame (default: the sensor's height, 0 m).")
def inspect(token: str | None, store: Path | None, out: Path | None, z: float | None) -> None:
    """Dump occupancy slices, a bird's-eye view and a summary of one sample.

    TOKEN is a sample token or a unique prefix of one (default, with --store: the store's first
    sample). Example: wysiwyg inspect 3e8750f3
    """
    from wysiwyg.pipeline.inspection import inspect_sample
    from wysiwyg.pipeline.store import StoreError, VisibilityStore

    if token is None:
        if store is None:
            raise click.UsageError("give a TOKEN, or --store to inspect that store's first sample")
        try:
            token = str(VisibilityStore.open(store).index.token[0])
        except StoreError as err:
            raise click.ClickException(str(err)) from err
    if store is None:
        holding = _stores_holding(token, Path("cache"))
        if not holding:
            raise click.ClickException(
                f"no store under cache/ holds sample {token!r}: run `wysiwyg preprocess --split train` "
                "(or --split val), or pass --store")
        store = holding[0]
    try:
        summary = inspect_sample(VisibilityStore.open(store), token, out, z)
    except StoreError as err:
        raise click.ClickException(str(err)) from err
    except KeyError as err:
        raise click.ClickException(f"{err.args[0]} (store {store})") from err
    except ValueError as err:
        raise click.BadParameter(str(err), param_hint="--z") from err
    click.echo(summary.text().rstrip())
    for path in summary.files:
        click.echo(f"wrote {path}")
