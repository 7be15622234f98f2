"""Raycasting speed on the real nuScenes sweep, beside OctoMap and the published anchors.

    .venv/bin/python bench/raycast_bench.py [--repeat 15]

Prints ms per instantaneous sweep and per 11-sweep temporal occupancy with 1 and 2 threads (timed
in alternation; the speed-up as the median of the call-by-call ratios and as the ratio of the best
times, which a spell of the VM's second core moves less); on one thread the 11 sweeps also as the
store's codes, which preprocess writes, against the counts and their encoding, alternating; voxel
steps per sweep and ns per step, and OctoMap's insertPointCloud (pyoctomap) for the same input, at the paper grid
(400 x 400 x 32, 0.25 m). bench/cores_bench.py gives what two processes get in the same minutes.
"""

from __future__ import annotations

import argparse
import sys

import numba
import numpy as np
from common import REAL_SWEEP, machine, median_ms, paired_ms, table
from wysiwyg.pipeline import raycast
from wysiwyg.pipeline.config import LogOddsConfig, load_config
from wysiwyg.pipeline.store import HIT_STEP, MISS_STEP, encode_counts
from wysiwyg.pipeline.sweeps import drop_near_sensor, load_sweep, moved_copies

SEQUENCE = 11


def octomap_ms(sweeps, origins, repeat: int) -> float | None:
    try:
        import pyoctomap
    except ImportError:
        return None

    def run() -> None:
        tree = pyoctomap.OcTree(0.25)
        tree.setProbHit(0.7)
        tree.setProbMiss(0.4)
        for pts, o in zip(sweeps, origins, strict=True):
            tree.insertPointCloud(np.ascontiguousarray(pts[:, :3], np.float64), np.asarray(o, np.float64))

    return median_ms(run, repeat=repeat, warmup=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=15)
    args = parser.parse_args()
    if not REAL_SWEEP.exists():
        sys.exit(f"{REAL_SWEEP} not found: the benchmark needs ../shared/data/real (or WYSIWYG_SHARED)")
    grid = load_config("paper").grid
    points = drop_near_sensor(load_sweep(REAL_SWEEP), 1.0)
    sweeps, origins = moved_copies(points, SEQUENCE)
    steps = raycast.voxel_steps(points, np.zeros(3), grid)
    steps_seq = sum(raycast.voxel_steps(s, o, grid) for s, o in zip(sweeps, origins, strict=True))
    raycast.instantaneous_visibility(points, np.zeros(3), grid)  # compile (or load the cache)
    raycast.temporal_counts(sweeps, origins, grid)

    def threads(n: int, fn):
        def run() -> None:
            numba.set_num_threads(n)
            fn(n)
        return run

    def one_sweep(t: int) -> None:
        raycast.instantaneous_visibility(points, np.zeros(3), grid, threads=t)

    def sequence(t: int) -> None:
        raycast.temporal_counts(sweeps, origins, grid, threads=t)

    def sequence_codes(t: int) -> None:  # the store's form, as preprocess writes it
        raycast.temporal_codes(sweeps, origins, grid, HIT_STEP, MISS_STEP, threads=t)

    def sequence_encoded(t: int) -> None:  # what preprocess wrote before: the counts, then their encoding
        encode_counts(raycast.temporal_counts(sweeps, origins, grid, threads=t))

    inst = paired_ms(threads(1, one_sweep), threads(2, one_sweep), args.repeat)
    temp = paired_ms(threads(1, sequence), threads(2, sequence), max(5, args.repeat // 2))
    rows = []
    for k, label in ((0, "wysiwyg, 1 thread"), (1, "wysiwyg, 2 threads")):
        rows.append((label, f"{inst[k]:.1f}", f"{temp[k]:.0f}", f"{1e6 * inst[k] / steps:.2f}",
                     f"{1e6 * temp[k] / steps_seq:.2f}"))
    numba.set_num_threads(1)
    rows.append(("two threads / one (median, call by call)", f"{inst[2]:.2f}x", f"{temp[2]:.2f}x", "", ""))
    rows.append(("two threads / one (best of each)", f"{inst[3]:.2f}x", f"{temp[3]:.2f}x", "", ""))
    codes = paired_ms(threads(1, sequence_codes), threads(1, sequence_encoded), max(5, args.repeat // 2))
    rows.append(("wysiwyg, 1 thread, as the store's codes", "", f"{codes[0]:.0f}", "",
                 f"{1e6 * codes[0] / steps_seq:.2f}"))
    rows.append(("  the counts, then encoded (alternating)", "", f"{codes[1]:.0f}", "",
                 f"{1e6 * codes[1] / steps_seq:.2f}"))
    clamped = median_ms(lambda: raycast.temporal_logodds(sweeps, origins, grid, LogOddsConfig(clamp=True)),
                        max(3, args.repeat // 3))
    rows.append(("wysiwyg, clamped (serial)", "", f"{clamped:.0f}", "", f"{1e6 * clamped / steps_seq:.2f}"))
    one = octomap_ms([points], np.zeros((1, 3)), max(3, args.repeat // 3))
    seq = octomap_ms(sweeps, origins, 3)
    if one is not None:
        rows.append(("OctoMap insertPointCloud (pyoctomap)", f"{one:.0f}", f"{seq:.0f}", "", ""))
    rows += [
        ("anchor: authors' C++ compute_logodds, here", "40", "250", "", ""),
        ("anchor: paper, i9-9980XE", "24.4", "", "", ""),
        ("anchor: OctoMap 1.10 C++, here", "150-240", "", "", ""),
        ("target", "<= 4", "<= 50", "", ""),
        ("target, two threads / one", ">= 1.7x", ">= 1.7x", "", ""),
    ]
    print(f"machine: {machine()}")
    print(f"input: {REAL_SWEEP.name}, {len(points)} points after dropping |x|,|y| < 1 m; "
          f"{SEQUENCE}-sweep sequence: the sweep moved 0.5 m and 0.5 deg per sweep")
    print(f"grid: {grid.shape} (z, y, x) at {grid.voxel} m; {steps} voxel steps per sweep "
          f"({steps / len(points):.0f} per ray), {steps_seq} over {SEQUENCE} sweeps")
    print()
    print(table(rows, ("", "ms / sweep", f"ms / {SEQUENCE} sweeps", "ns / step", f"ns / step ({SEQUENCE})")))


if __name__ == "__main__":
    main()
