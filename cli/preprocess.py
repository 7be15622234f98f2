"""``wysiwyg preprocess``: raycast a split into the zarr visibility store, on dask."""

from __future__ import annotations

import contextlib
from pathlib import Path

import click
from tqdm import tqdm
from wysiwyg.cli.common import config_option, dataroot_option, resolve_config


@click.command()
@click.option("--split", default="train", show_default=True,
              help="train or val (mapped to mini_train / mini_val on v1.0-mini), or any devkit split name.")
@click.option("--workers", type=click.IntRange(0, 256), default=2, show_default=True,
              help="Worker processes of the local dask cluster; 0 runs in this process without dask.")
@dataroot_option
@click.option("--version", "version", default=None,
              help="Table folder to read (default: the one --dataroot holds, v1.0-mini first).")
@config_option
@click.option("--store", type=click.Path(path_type=Path), default=None,
              help="Store to write (default cache/<version>-<split>-<config>.zarr). An existing store of "
              "the same inputs is resumed.")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Use the dask cluster at this scheduler address (tcp://host:8786) instead of a local one.")
@click.option("--skip-bad", is_flag=True,
              help="Record samples with missing or truncated sweep files in the store and go on.")
@click.option("--no-objects", is_flag=True,
              help="Do not build the object database (train split); such a store trains only with --augment none.")
@click.option("--overwrite", is_flag=True, help="Replace an existing store instead of resuming it.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def preprocess(split: str, workers: int, dataroot: Path, version: str | None, config_name: str,
               store: Path | None, scheduler: str | None, skip_bad: bool, no_objects: bool, overwrite: bool,
               quiet: bool) -> None:
    """Compute instantaneous visibility and temporal occupancy of every sample of a split.

    Example: wysiwyg preprocess --split train --workers 2
    """
    from wysiwyg.pipeline import preprocess as stage
    from wysiwyg.pipeline.nuscenes_index import DatasetError
    from wysiwyg.pipeline.store import StoreError

    cfg = resolve_config(config_name)
    bars: list[tqdm] = []

    def on_start(total: int, todo: int) -> None:
        if total - todo:
            click.echo(f"resuming: {total - todo} of {total} samples already in the store")
        bars.append(tqdm(total=total, initial=total - todo, unit="sample", disable=quiet,
                         desc=f"preprocess {split}", smoothing=0.1))

    try:  # the dataset's checks first, before any cluster starts
        prepared = stage.prepare(dataroot, split, cfg, version, skip_bad)
    except (DatasetError, stage.PreprocessError) as err:
        raise click.ClickException(str(err)) from err
    with contextlib.ExitStack() as stack:
        if workers == 0 and scheduler is None:
            executor = stage.execute_serial
        else:
            clients: list = []

            def executor(jobs, settings):
                if not jobs:  # a finished store: no cluster to start (2 s on a small machine)
                    return iter(())
                if not clients:
                    if scheduler is not None:
                        from distributed import Client

                        clients.append(stack.enter_context(Client(scheduler)))
                    else:
                        clients.append(stack.enter_context(stage.local_cluster(workers)))
                    click.echo(f"dask dashboard: {clients[0].dashboard_link}")
                return stage.execute_dask(jobs, settings, clients[0])
        try:
            summary = stage.preprocess(dataroot, split, cfg, store, version, executor, skip_bad, overwrite,
                                       objects=not no_objects, on_start=on_start,
                                       on_result=lambda r: bars[0].update(1), prepared=prepared)
        except (DatasetError, StoreError, stage.PreprocessError) as err:
            raise click.ClickException(str(err)) from err
        finally:
            for bar in bars:
                bar.close()
    click.echo(f"store: {summary.store} ({summary.version} {summary.split}: {summary.samples} samples, "
               f"{summary.computed} computed now, {len(summary.skipped_bad)} bad, "
               f"{summary.nonfinite} non-finite points dropped) in {summary.seconds:.1f} s")
    if summary.objects:
        click.echo(f"object database: {summary.objects} objects in {summary.store}")
