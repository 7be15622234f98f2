"""``wysiwyg simulate``: write the synthetic nuScenes-format dataset."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import click
from tqdm import tqdm

SYNTHETIC_MARKER = ".wysiwyg-synthetic"


@click.command()
@click.option("--dataroot", type=click.Path(file_okay=False, path_type=Path), default=Path("data/nuscenes"),
              show_default=True, help="Folder to write the dataset into (nuScenes layout).")
@click.option("--version", "version", type=click.Choice(["v1.0-mini", "v1.0-trainval"]), default="v1.0-mini",
              show_default=True, help="v1.0-mini: the 10 mini scenes (8 mini_train, 2 mini_val); "
              "v1.0-trainval: --scenes N scenes with real train/val names, about 4:1.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Random seed; the same seed writes byte-identical files.")
@click.option("--scenes", type=click.IntRange(2, 850), default=None,
              help="Number of scenes (v1.0-trainval only; default 10).")
@click.option("--duration", type=click.FloatRange(0.5, 60.0), default=20.0, show_default=True,
              help="Seconds per scene (keyframes at 2 Hz, sweeps at 20 Hz).")
@click.option("--preview", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write a bird's-eye PNG of one keyframe with its boxes to this path.")
@click.option("--overwrite", is_flag=True,
              help="Replace a synthetic dataset already in --dataroot (never touches real nuScenes).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def simulate(dataroot: Path, version: str, seed: int, scenes: int | None, duration: float,
             preview: Path | None, overwrite: bool, quiet: bool) -> None:
    """Simulate a street world seen by a 32-beam LiDAR and write it in nuScenes format.

    Example: wysiwyg simulate --dataroot data/nuscenes --version v1.0-mini --seed 0
    """
    from wysiwyg.pipeline.simulate.preview import render_keyframe_bev
    from wysiwyg.pipeline.simulate.writer import simulate_dataset, sweeps_total

    if version == "v1.0-mini" and scenes is not None:
        raise click.BadParameter("v1.0-mini always has its 10 scenes; use --version v1.0-trainval",
                                 param_hint="--scenes")
    if (dataroot / version).exists():
        if not overwrite:
            raise click.ClickException(f"{dataroot / version} already exists; use --overwrite to replace it")
        if not (dataroot / SYNTHETIC_MARKER).exists():
            raise click.ClickException(
                f"{dataroot} holds a dataset that wysiwyg did not write (no {SYNTHETIC_MARKER}); "
                "refusing to overwrite it: choose another --dataroot")
        for folder in (version, "samples", "sweeps", "maps"):
            shutil.rmtree(dataroot / folder, ignore_errors=True)
    dataroot.mkdir(parents=True, exist_ok=True)
    (dataroot / SYNTHETIC_MARKER).write_text(f"synthetic nuScenes-format data, seed {seed}\n")
    start = time.perf_counter()
    with tqdm(total=sweeps_total(version, scenes, duration), unit="sweep", disable=quiet,
              desc=f"simulate {version}") as bar:
        summary = simulate_dataset(dataroot, version, seed, scenes, duration, progress=bar.update)
    seconds = time.perf_counter() - start
    click.echo(f"wrote {summary.scenes} scenes, {summary.samples} samples, {summary.sweeps} sweeps "
               f"({summary.points_per_sweep:.0f} points each), {summary.annotations} annotations "
               f"to {dataroot} in {seconds:.1f} s")
    if preview is not None:
        token = render_keyframe_bev(dataroot, version, preview)
        click.echo(f"preview of sample {token}: {preview}")
