"""Preprocess throughput with 1 and 2 dask workers, store size, and the trainval projection.

    .venv/bin/python bench/preprocess_bench.py [--dataroot data/nuscenes] [--split val] [--config paper]

Needs a dataset (`make demo` writes the synthetic mini set to data/nuscenes). Each run writes a
fresh store in a temporary folder; the local cluster's start and the devkit index (built once on
the client) are not timed, the workers' first compile (or numba cache load) is.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

from common import machine, table
from wysiwyg.pipeline.config import load_config
from wysiwyg.pipeline.preprocess import execute_dask, preprocess
from wysiwyg.pipeline.store import VisibilityStore

TRAINVAL_SAMPLES = 34_149


def run(dataroot: Path, split: str, cfg, workers: int, folder: Path) -> tuple[float, int, dict]:
    from distributed import Client, LocalCluster

    store = folder / f"w{workers}.zarr"
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        client.wait_for_workers(workers)
        started: list[float] = []  # timed from the plan on: the devkit index is built once per split
        summary = preprocess(dataroot, split, cfg, store_path=store,
                             executor=lambda jobs, settings: execute_dask(jobs, settings, client),
                             on_start=lambda total, todo: started.append(time.perf_counter()))
        seconds = time.perf_counter() - started[0]
    return seconds, summary.samples, VisibilityStore.open(store).bytes_per_sample()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataroot", type=Path, default=Path("data/nuscenes"))
    parser.add_argument("--split", default="val")
    parser.add_argument("--config", default="paper")
    args = parser.parse_args()
    if not args.dataroot.exists():
        sys.exit(f"{args.dataroot} not found: run `make demo` or `wysiwyg simulate --dataroot {args.dataroot}`")
    cfg = load_config(args.config)
    rows, rates = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            seconds, samples, size = run(args.dataroot, args.split, cfg, workers, Path(tmp))
            rates[workers] = samples / seconds
            rows.append((workers, samples, f"{seconds:.1f}", f"{rates[workers]:.2f}",
                         f"{size['instantaneous'] / 1e3:.0f}", f"{size['temporal'] / 1e3:.0f}",
                         f"{(size['instantaneous'] + size['temporal']) / 1e3:.0f}"))
    total_kb = float(rows[-1][-1])
    print(f"machine: {machine()}")
    print(f"dataset: {args.dataroot} {args.split}, config {cfg.name} (grid {cfg.grid.shape}, "
          f"{cfg.sweeps.n_sweeps} previous sweeps, {cfg.logodds.clamp and 'clamped' or 'unclamped'})")
    print()
    print(table(rows, ("workers", "samples", "s", "samples/s", "KB instantaneous", "KB temporal", "KB both")))
    print()
    print(f"scaling 1 -> 2 workers: {rates[2] / rates[1]:.2f}x (target >= 1.8x)")
    print(f"store per sample: {total_kb:.0f} KB (target <= 500 KB at the paper grid)")
    print(f"projection for nuScenes trainval ({TRAINVAL_SAMPLES} samples) on this machine, 2 workers: "
          f"{TRAINVAL_SAMPLES / rates[2] / 3600:.1f} h, {TRAINVAL_SAMPLES * total_kb / 1e6:.1f} GB")


if __name__ == "__main__":
    main()
