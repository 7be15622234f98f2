"""The object database as the loader uses it: opening its index, reading pasted objects' points.

    .venv/bin/python bench/objects_bench.py --store cache/v1.0-mini-mini_train-paper.zarr [--reads 200]

Prints the time and the resident memory to open the database of a train store (the index of
every object in memory, no points), the time to read one object's points on demand, and a
projection of both to nuScenes train (28,130 samples) from the per-sample figures.
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import numpy as np
from common import machine, table
from wysiwyg.pipeline.objects import open_objects
from wysiwyg.pipeline.store import COMPLETE, VisibilityStore

TRAIN_SAMPLES = 28_130


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", type=Path, required=True)
    parser.add_argument("--reads", type=int, default=200)
    args = parser.parse_args()
    store = VisibilityStore.open(args.store)
    index = store.index
    samples = np.flatnonzero(store.status() == COMPLETE)
    before = rss_mb()
    start = time.perf_counter()
    db = open_objects(store.group, index, samples, store.path, store.rebuild_command())
    open_s = time.perf_counter() - start
    grown = rss_mb() - before
    rng = np.random.default_rng(0)
    picks = rng.choice(len(db), size=min(args.reads, len(db)), replace=False)
    start = time.perf_counter()
    points = sum(len(db.object_points(int(k))) for k in picks)
    read_ms = 1e3 * (time.perf_counter() - start) / len(picks)
    n = len(samples)
    scale = TRAIN_SAMPLES / n
    print(f"machine: {machine()}")
    print(f"store: {args.store} ({n} samples, {len(db)} objects, {int(db.num_points.sum()):,} object points)")
    print()
    print(table([
        ("open the database (index in memory)", f"{open_s:.2f} s", f"{open_s * scale:.0f} s"),
        ("resident memory it adds", f"{grown:.1f} MB", f"{grown * scale:.0f} MB"),
        ("read one object's points on demand", f"{read_ms:.2f} ms ({points / len(picks):.0f} points)", "the same"),
    ], ("", "this store", f"projected, nuScenes train ({TRAIN_SAMPLES:,} samples)")))


if __name__ == "__main__":
    main()
