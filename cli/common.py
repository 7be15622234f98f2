"""Options and conversions shared by the stage commands."""

from __future__ import annotations

from pathlib import Path

import click
from wysiwyg.pipeline.config import Config, ConfigError, load_config, preset_names


def config_option(f):
    return click.option("--config", "config_name", default="paper", show_default=True,
                        help=f"Config preset ({', '.join(preset_names())}) or path of a TOML file.")(f)


def dataroot_option(f):
    return click.option("--dataroot", type=click.Path(file_okay=False, path_type=Path),
                        default=Path("data/nuscenes"), show_default=True,
                        help="nuScenes folder (holding v1.0-mini/ or v1.0-trainval/, samples/, sweeps/).")(f)


def device_option(f):
    return click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
                        help="Where to run: auto takes CUDA when a GPU is available, else the CPU.")(f)


def resolve_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise click.BadParameter("no CUDA device is available here", param_hint="--device")
    return name


def resolve_config(name: str) -> Config:
    try:
        return load_config(name)
    except ConfigError as err:
        raise click.BadParameter(str(err), param_hint="--config") from err
