"""The training loader's memory and its throughput with DataLoader workers.

    .venv/bin/python bench/loader_workers_bench.py --store cache/v1.0-mini-mini_train-paper.zarr \\
        [--config paper] [--items 20] [--workers 2] [--mode drilling] [--json PATH]

Resident memory of this process at start (imports done), with the train dataset open (the store's
index and the object database's index), and after --items items in this process (the scratch of
both Alg. 1 paths made, the opened object arrays cached); then items/s in this process and with
--workers DataLoader worker processes over as many other items each, and the peak resident memory
of a worker. The dataset's own memory is projected to nuScenes train (28,130 samples) by scaling
what opening it added by the samples. Each process runs one thread.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numba
import numpy as np
import psutil
import torch
from common import machine, table
from torch.utils.data import DataLoader
from wysiwyg.model.dataset import StoreDataset
from wysiwyg.pipeline.config import load_config

NUSCENES_TRAIN_SAMPLES = 28_130


def rss_mb(process: psutil.Process) -> float:
    return process.memory_info().rss / 2**20


def items_as_they_are(items: list) -> list:
    return items  # the items' cost, not the batching's


def one_thread(_worker: int = 0) -> None:
    numba.set_num_threads(1)
    torch.set_num_threads(1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", type=Path, required=True)
    parser.add_argument("--config", default="paper")
    parser.add_argument("--items", type=int, default=20, help="items timed in this process and per worker")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--mode", default="drilling", choices=["naive", "culling", "drilling"])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    one_thread()
    me = psutil.Process(os.getpid())
    cfg = load_config(args.config)
    start = rss_mb(me)
    ds = StoreDataset(args.store, cfg, train=True, augment_mode=args.mode)
    opened = rss_mb(me)
    n = min(args.items, len(ds) // (args.workers + 1))
    begin = time.perf_counter()
    pasted = [ds[k].pasted for k in range(n)]
    single = n / (time.perf_counter() - begin)
    after = rss_mb(me)

    # the workers take other items than the ones above, so that no cache is shared
    rest = torch.utils.data.Subset(ds, range(n, n + n * args.workers))
    loader = DataLoader(rest, batch_size=1, shuffle=False, num_workers=args.workers, worker_init_fn=one_thread,
                        collate_fn=items_as_they_are)
    peak_worker = 0.0
    items = 0
    begin = time.perf_counter()
    for _ in loader:
        items += 1
        if items == 1:  # the workers' start-up is not throughput
            begin = time.perf_counter()
        for child in me.children():
            try:
                peak_worker = max(peak_worker, rss_mb(child))
            except psutil.NoSuchProcess:
                pass
    parallel = (items - 1) / (time.perf_counter() - begin)
    dataset_mb = opened - start
    projected = dataset_mb * NUSCENES_TRAIN_SAMPLES / len(ds.samples)
    rows = [
        ("resident at start (imports)", f"{start:.0f} MB"),
        ("with the train dataset open", f"{opened:.0f} MB (+{dataset_mb:.1f} MB for {len(ds.samples)} samples)"),
        ("dataset's part, projected to nuScenes train", f"{projected:.0f} MB ({NUSCENES_TRAIN_SAMPLES:,} samples)"),
        (f"after {n} items in this process", f"{after:.0f} MB"),
        ("peak resident of a DataLoader worker", f"{peak_worker:.0f} MB"),
        ("items/s, this process", f"{single:.2f}"),
        (f"items/s, {args.workers} workers", f"{parallel:.2f} ({parallel / single:.2f}x)"),
        ("objects pasted per item", f"{np.mean(pasted):.2f}"),
    ]
    print(f"machine: {machine()}")
    print(f"store: {args.store} ({len(ds.samples)} samples), config {cfg.name}, augmentation {args.mode}, "
          f"{n} items in this process, {items} with workers")
    print(table(rows, ("", "")))
    if args.json:
        args.json.write_text(json.dumps({
            "start_mb": start, "opened_mb": opened, "after_items_mb": after, "worker_peak_mb": peak_worker,
            "projected_dataset_mb": projected, "items_per_s": single, "items_per_s_workers": parallel,
            "workers": args.workers, "speedup": parallel / single, "samples": len(ds.samples),
        }, indent=2))


if __name__ == "__main__":
    main()
