"""The training loader's memory and its throughput with DataLoader workers.

    .venv/bin/python bench/loader_workers_bench.py --store cache/v1.0-mini-mini_train-paper.zarr \\
        [--config paper] [--items 20] [--workers 2] [--batch-size 1] [--no-recycle] [--mode drilling] [--json PATH]

Resident memory of this process at start (imports done), with the train dataset open, and after
--items items (the scratch of both Alg. 1 paths made, the opened object arrays cached); the
arrays the dataset holds (the store's index and the object database's index: what grows with
the dataset), projected to nuScenes train (28,130 samples) by the store's samples; then items/s
over the same --items x --workers items, batches of --batch-size items through the training's
collate (released after use, as training does), in this process and with --workers DataLoader
worker processes (forked from the warm process; each worker's first 3 batches, its start-up and
the batches in flight that make its recycled segments, once in a training, are not timed), the best
of --repeat alternating runs of each, the CPU time an item costs in either (the workers' user
and system time, this process's), and the peak resident memory of a worker (VmHWM; the shared
batches it holds count there and in this process). Each
process runs one thread.
"""

from __future__ import annotations

import argparse
import dataclasses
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
from wysiwyg.model.anchors import head_anchors
from wysiwyg.model.batch_memory import share_by_name
from wysiwyg.model.dataset import Collate, StoreDataset
from wysiwyg.pipeline.config import load_config

NUSCENES_TRAIN_SAMPLES = 28_130
WARM_BATCHES_PER_WORKER = 3  # untimed: a worker's start-up and the batches that make its segments


def rss_mb(process: psutil.Process) -> float:
    return process.memory_info().rss / 2**20


def status_mb(process: psutil.Process, field: str) -> float:
    """A memory field of /proc/PID/status (VmHWM: the peak resident memory; RssShmem: the shared
    memory in it) in MB."""
    for line in Path(f"/proc/{process.pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def held_array_bytes(obj: object, depth: int = 0, seen: set | None = None) -> int:
    """Bytes of the numpy arrays an object holds, through its attributes (what grows with the
    dataset: the store's index, the object database's index)."""
    seen = set() if seen is None else seen
    if id(obj) in seen or depth > 4:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        children = [getattr(obj, f.name) for f in dataclasses.fields(obj)]
    elif hasattr(obj, "__dict__"):
        children = list(vars(obj).values())
    elif isinstance(obj, (list, tuple)):
        children = list(obj)
    else:
        children = []
    return sum(held_array_bytes(c, depth + 1, seen) for c in children)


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
    parser.add_argument("--repeat", type=int, default=3, help="runs of each measurement, the best kept")
    parser.add_argument("--batch-size", type=int, default=1, help="items a batch (the paper config trains with 3)")
    parser.add_argument("--no-recycle", action="store_true",
                        help="the workers make every batch in fresh shared memory (not recycled after release)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    one_thread()
    share_by_name()  # as training does with workers
    me = psutil.Process(os.getpid())
    cfg = load_config(args.config)
    start = rss_mb(me)
    ds = StoreDataset(args.store, cfg, train=True, augment_mode=args.mode)
    opened = rss_mb(me)
    held = held_array_bytes(ds) / 2**20
    n = min(args.items, len(ds) // (args.workers + 1)) // args.batch_size * args.batch_size
    for k in range(n):  # warm: compiled kernels, scratch, opened object arrays
        ds[k]
    after = rss_mb(me)
    # the same items timed in this process and by the workers (forked from this warm process)
    timed = range(n, n + n * args.workers)
    # batches of one through the training's collate (targets of both heads, tensors), as training
    # takes them: what a worker hands over is tensors in shared memory
    collate = Collate(cfg, head_anchors(cfg.grid, cfg.detector), train=True, recycle=not args.no_recycle)
    pasted = []
    b = args.batch_size

    def in_process() -> tuple[float, float, float, float]:
        """items/s, the ms an item and a collate take, and the system CPU ms of an item."""
        item_s = collate_s = 0.0
        pasted.clear()
        system = me.cpu_times().system
        for start in range(0, len(timed), b):
            t0 = time.perf_counter()
            items = [ds[k] for k in timed[start:start + b]]
            t1 = time.perf_counter()
            batch = collate(items)
            pasted.extend(batch.pasted)
            batch.release()  # as training does after a step (nothing to hand back here)
            t2 = time.perf_counter()
            item_s, collate_s = item_s + t1 - t0, collate_s + t2 - t1
        system = 1e3 * (me.cpu_times().system - system) / len(timed)
        return len(timed) / (item_s + collate_s), 1e3 * item_s / len(timed), 1e3 * collate_s / len(timed), system

    def with_workers() -> tuple[float, float, tuple[float, float, float]]:
        """items/s, a worker's peak memory, and the CPU ms an item costs: the workers' user and
        system time, this process's."""
        # the workers' start-up, and their first batches (a worker's batches in flight make its
        # recycled segments, once in a training), are not throughput: items before the timed ones
        warm = list(range((WARM_BATCHES_PER_WORKER * args.workers - 1) * b))
        loader = DataLoader(torch.utils.data.Subset(ds, warm + list(timed)), batch_size=b, shuffle=False,
                            num_workers=args.workers, worker_init_fn=one_thread, collate_fn=collate)
        batches = iter(loader)
        for _ in range(len(warm) // b + 1):
            next(batches).release()
        workers = me.children()
        before = [w.cpu_times() for w in workers]
        mine = time.process_time()
        begin = time.perf_counter()
        for _ in range(len(timed) // b - 1):
            next(batches).release()  # as training does after a step: the worker reuses its memory
        timed_items = (len(timed) // b - 1) * b
        rate = timed_items / (time.perf_counter() - begin)
        mine = time.process_time() - mine
        after = [w.cpu_times() for w in workers]  # the workers are still up
        peak = max(status_mb(w, "VmHWM") for w in workers)
        shared = max(status_mb(w, "RssShmem") for w in workers)
        del batches
        per_item = 1e3 / timed_items
        cpu = (per_item * sum(a.user - b.user for a, b in zip(after, before, strict=True)),
               per_item * sum(a.system - b.system for a, b in zip(after, before, strict=True)), per_item * mine)
        return rate, (peak, shared), cpu

    # best of --repeat runs each, alternating, so that a slow spell of the machine hits both alike
    runs = [(*in_process(), *with_workers()) for _ in range(args.repeat)]
    best = max(range(len(runs)), key=lambda r: runs[r][0])
    single, item_ms, collate_ms, single_system = runs[best][:4]
    best_workers = max(range(len(runs)), key=lambda r: runs[r][4])
    parallel, _, (worker_user, worker_system, main_cpu) = runs[best_workers][4:]
    peak_worker, shared_worker = max(r[5] for r in runs)
    pair_ratios = [r[4] / r[0] for r in runs]
    n_store = len(ds.status)
    projected = held * NUSCENES_TRAIN_SAMPLES / n_store
    rows = [
        ("resident at start (imports)", f"{start:.0f} MB"),
        ("with the train dataset open", f"{opened:.0f} MB (+{opened - start:.1f} MB)"),
        ("arrays the dataset holds (store and object indices)", f"{held:.1f} MB for {n_store} samples"),
        ("those, projected to nuScenes train", f"{projected:.0f} MB ({NUSCENES_TRAIN_SAMPLES:,} samples)"),
        (f"after {n} items in this process", f"{after:.0f} MB"),
        ("peak resident of a DataLoader worker", f"{peak_worker:.0f} MB ({shared_worker:.0f} MB of shared batches "
                                                 "at the end, counted in this process too)"),
        ("items/s, this process", f"{single:.2f} (an item {item_ms:.0f} ms, its collate {collate_ms:.0f} ms; "
                                  f"{single_system:.0f} ms of it system time)"),
        (f"items/s, {args.workers} workers", f"{parallel:.2f} ({parallel / single:.2f}x)"),
        ("CPU ms an item costs with workers", f"workers {worker_user:.0f} user + {worker_system:.0f} system, "
                                              f"this process {main_cpu:.0f}"),
        ("runs (this process / workers, items/s)", " ".join(f"{r[0]:.1f}/{r[4]:.1f}" for r in runs)),
        ("workers / this process, run by run", " ".join(f"{x:.2f}x" for x in pair_ratios)
         + f" (median {np.median(pair_ratios):.2f}x)"),
        ("objects pasted per item", f"{np.mean(pasted):.2f}"),
    ]
    print(f"machine: {machine()}")
    print(f"store: {args.store} ({n_store} samples, {len(ds)} train frames), config {cfg.name}, augmentation "
          f"{args.mode}; {n} items to warm, then the same {len(timed)} timed in this process and with workers")
    print(table(rows, ("", "")))
    if args.json:
        args.json.write_text(json.dumps({
            "start_mb": start, "opened_mb": opened, "after_items_mb": after, "worker_peak_mb": peak_worker,
            "worker_shared_mb": shared_worker,
            "held_mb": held, "projected_held_mb": projected, "items_per_s": single, "items_per_s_workers": parallel,
            "workers": args.workers, "speedup": parallel / single, "samples": n_store,
            "item_ms": item_ms, "collate_ms": collate_ms, "speedup_per_run": pair_ratios,
            "system_ms": single_system, "worker_user_ms": worker_user, "worker_system_ms": worker_system,
            "main_cpu_ms": main_cpu, "batch_size": b, "recycle": not args.no_recycle,
        }, indent=2))


if __name__ == "__main__":
    main()
