"""Loader throughput with and without object augmentation, training step time, peak memory.

    .venv/bin/python bench/train_bench.py [--store cache/v1.0-mini-mini_train-tiny.zarr] [--steps 5]

The loader figures use the store's config; the step times use batches of the store's samples
at the tiny and paper grids (a paper store is not needed), for the anchor heads (tiny, paper)
and the center head (center_tiny, center). Needs `make demo` first.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch
from common import machine, table
from wysiwyg.model.anchors import head_anchors
from wysiwyg.model.dataset import Collate, StoreDataset
from wysiwyg.model.run import build_model
from wysiwyg.model.train import batch_loss
from wysiwyg.pipeline.config import load_config
from wysiwyg.pipeline.store import VisibilityStore


def loader_rate(store: Path, cfg, mode: str, n: int, exact: bool = False, per_class: int | None = None) -> float:
    augment = dataclasses.replace(cfg.augment, mode=mode, max_per_class=per_class or cfg.augment.max_per_class)
    ds = StoreDataset(store, dataclasses.replace(cfg, augment=augment), train=True, exact=exact)
    ds[0]  # compile
    start = time.perf_counter()
    for i in range(1, n + 1):
        ds[i % len(ds)]
    return n / (time.perf_counter() - start)


def step_time(cfg, items, steps: int) -> float:
    torch.manual_seed(0)
    model = build_model(cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    anchors = head_anchors(cfg.grid, cfg.detector)
    batch = Collate(cfg, anchors, train=True)(items)
    times = []
    for _ in range(steps + 1):
        start = time.perf_counter()
        loss = batch_loss(model, batch, torch.device("cpu")).total
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        times.append(time.perf_counter() - start)
    return float(np.median(times[1:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", type=Path, default=Path("cache/v1.0-mini-mini_train-tiny.zarr"))
    parser.add_argument("--samples", type=int, default=12)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--only-steps", action="store_true", help="the step times only, not the loader's rates")
    args = parser.parse_args()
    if not args.store.exists():
        sys.exit(f"{args.store} not found: run `make demo` first (or pass --store)")
    store_cfg_name = VisibilityStore.open(args.store).spec.grid
    cfg = load_config("tiny") if store_cfg_name == load_config("tiny").grid else load_config("paper")
    rows = []
    if not args.only_steps:
        rows.append(("loader, no augmentation", f"{loader_rate(args.store, cfg, 'none', args.samples):.2f} samples/s"))
    for per_class, label in ((None, "config's objects (up to 2 per class)"), (1, "one object per class")):
        for exact in (False, True):
            if args.only_steps:
                continue
            rate = loader_rate(args.store, cfg, "drilling", args.samples, exact, per_class)
            rows.append((f"loader, drilling, {label}, {'full recompute' if exact else 'path by the cost model'}",
                         f"{rate:.2f} samples/s"))
    ds = StoreDataset(args.store, dataclasses.replace(cfg, augment=dataclasses.replace(cfg.augment, mode="none")),
                      train=False)
    for name in ("tiny", "center_tiny", "paper", "center"):
        c = load_config(name)
        items = []
        for k in range(c.train.batch_size):  # the same points on the config's own grid
            it = ds[k]
            items.append(dataclasses.replace(it, codes=np.zeros(c.grid.shape, np.uint8),
                                             table=np.full(256, 0.5, np.float32)))
        rows.append((f"train step, {name} (batch {c.train.batch_size})", f"{step_time(c, items, args.steps):.2f} s"))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rows.append(("peak resident memory of this process", f"{peak:.0f} MB"))
    print(f"machine: {machine()}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"store: {args.store}")
    print()
    print(table(rows, ("", "")))


if __name__ == "__main__":
    main()
