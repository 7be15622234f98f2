"""What two busy processes get from this machine against one: the ceiling for DataLoader workers
and for a kernel's second thread.

    .venv/bin/python bench/cores_bench.py [--seconds 6]

Runs a compute-bound loop and the one-thread instantaneous raycast of the real sweep
(../shared/data/real) in one process, then in two side by side, and prints the calls/s of each
and their ratio. On a VM whose second core is shared with other guests the ratio drops below 2
for memory-bound work first.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time

import numba
import numpy as np
from common import REAL_SWEEP, machine, table


def _work(kind: str, seconds: float, ready, results) -> None:
    numba.set_num_threads(1)
    if kind == "raycast":
        from wysiwyg.pipeline import raycast
        from wysiwyg.pipeline.config import load_config
        from wysiwyg.pipeline.sweeps import drop_near_sensor, load_sweep

        grid = load_config("paper").grid
        points = drop_near_sensor(load_sweep(REAL_SWEEP), 1.0)

        def call() -> None:
            raycast.instantaneous_visibility(points, np.zeros(3), grid, threads=1)
    else:
        @numba.njit(cache=False)
        def spin(n: int) -> float:
            x = 0.0
            for i in range(n):
                x = x * 0.999999 + i * 1e-9
            return x

        def call() -> None:
            spin(2_000_000)
    call()  # compile
    ready.put(None)
    time.sleep(0.5)  # until every process is ready
    n, begin = 0, time.perf_counter()
    while time.perf_counter() - begin < seconds:
        call()
        n += 1
    results.put(n / (time.perf_counter() - begin))


def calls_per_s(kind: str, processes: int, seconds: float) -> float:
    ready, results = mp.Queue(), mp.Queue()
    workers = [mp.Process(target=_work, args=(kind, seconds, ready, results)) for _ in range(processes)]
    for w in workers:
        w.start()
    for _ in workers:
        ready.get()
    total = sum(results.get() for _ in workers)
    for w in workers:
        w.join()
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=6.0)
    args = parser.parse_args()
    if not REAL_SWEEP.exists():
        sys.exit(f"{REAL_SWEEP} not found: the benchmark needs ../shared/data/real (or WYSIWYG_SHARED)")
    rows = []
    for kind, what in (("spin", "compute-bound loop"), ("raycast", "instantaneous raycast, real sweep")):
        one = max(calls_per_s(kind, 1, args.seconds), calls_per_s(kind, 1, args.seconds))
        two = calls_per_s(kind, 2, args.seconds)
        rows.append((what, f"{one:.1f}", f"{two:.1f}", f"{two / one:.2f}x"))
    print(f"machine: {machine()}")
    print(table(rows, ("one thread a process", "calls/s, one process", "two processes together", "ratio")))


if __name__ == "__main__":
    main()
