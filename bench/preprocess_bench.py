"""Preprocess per stage, throughput with 1 and 2 dask workers, store size, the trainval projection.

    .venv/bin/python bench/preprocess_bench.py [--dataroot data/nuscenes] [--split train] [--config paper]
        [--repeats 2] [--json PATH]

The stages (one worker process of the pipeline's cluster, one thread, medians per sample over
--samples samples, timed around the calls `preprocess.run_job` makes): reading the sweeps, the
raycast (both volumes), the object crop (train split) and the store's write (both volumes, the
objects, the marks). --json writes them and
the two throughputs (read_ms, raycast_ms, objects_ms, write_ms, total_ms, samples_per_s_1_worker,
samples_per_s_2_workers).

Needs a dataset (`make demo` writes the synthetic mini set to data/nuscenes). Each run writes a
fresh store in a temporary folder; the local cluster's start and the devkit index (built once for
all runs) are not timed. What a worker's first sample pays once (the imports, the kernels' load
from numba's cache) is timed apart, before the samples, and the rates are those of the samples:
the rate a split of tens of thousands of samples runs at. The table also gives each run's rate
with that start added. The one- and two-worker runs alternate (1 2 2 1 1 2 ...), --repeats times
each, and each size's best rate counts; the scaling of each pair is printed too. After each run
its store is flushed to disk (`flush s`, not in the rate: the kernel's writeback, which a long run
pays alongside) and deleted, so that no run is charged with an earlier run's writeback.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from common import machine, table
from wysiwyg.pipeline import objects as object_db
from wysiwyg.pipeline.config import load_config
from wysiwyg.pipeline.nuscenes_index import build_index, check_tables, find_version, missing_sweeps, split_scenes
from wysiwyg.pipeline.preprocess import (
    TRAIN_SPLITS,
    Job,
    Prepared,
    compute_volumes,
    execute_dask,
    local_cluster,
    open_store,
    plan,
    preprocess,
)
from wysiwyg.pipeline.store import COMPRESSOR, VisibilityStore
from wysiwyg.pipeline.sweeps import load_sample_sweeps

TRAINVAL_SAMPLES = 34_149
TRAIN_SAMPLES = 28_130


def start_worker(job: Job, cfg) -> None:
    """Worker side: what a worker's first sample pays once (the imports, the kernels' load from
    numba's cache or their compile), paid here on the split's first sample, the write aside."""
    from numcodecs import Zstd

    sample = load_sample_sweeps(list(job.files), job.transforms, job.dts, cfg.sweeps.near_radius)
    inst, _ = compute_volumes(sample.points, sample.origins, cfg.grid, cfg.logodds, 1)
    if job.boxes is not None:
        object_db.extract_objects(sample, job.boxes)
    Zstd(level=COMPRESSOR.level).encode(inst)


def prepare_timed(dataroot: Path, split: str, cfg) -> tuple[Prepared, float, float, int]:
    """`prepare`'s steps, timed: (the prepared split, s to load the version's tables with the
    devkit, s to index the split and check its sweep files, samples in the version). The devkit's
    import (a fixed 2-3 s) is not timed."""
    from nuscenes import NuScenes

    dataroot = Path(dataroot).resolve()
    version = find_version(dataroot)
    split_name, _ = split_scenes(version, split)
    check_tables(dataroot, version)
    t0 = time.perf_counter()
    nusc = NuScenes(version, str(dataroot), verbose=False)
    t1 = time.perf_counter()
    index = build_index(nusc, split_name, cfg.sweeps.n_sweeps)
    missing = missing_sweeps(index, dataroot)
    index_s = time.perf_counter() - t1
    if missing:
        sys.exit(f"{len(missing)} sweep files of {split_name} are missing under {dataroot} (first: {missing[0][1]})")
    return Prepared(dataroot, version, split_name, index), t1 - t0, index_s, len(nusc.sample)


@dataclass(frozen=True)
class Run:
    """One run of the split on a local cluster."""

    seconds: float  # the samples, from the plan to the last result
    start: float  # the workers' one-off start, timed apart
    flush: float  # the store's flush to disk after the run
    samples: int
    size: dict  # bytes per sample: each volume's and the object database's
    job_seconds: list[float]  # each sample's time in run_job, in its worker
    workers: int

    @property
    def busy(self) -> float:
        """The share of the workers' wall time spent in run_job: 1 when the pipeline never keeps a
        worker waiting, whatever the machine does to each worker's speed."""
        return sum(self.job_seconds) / (self.seconds * self.workers)


def run(prepared: Prepared, cfg, workers: int, folder: Path, repeat: int) -> Run:
    """Runs the split on a new local cluster of ``workers`` into a fresh store, which is flushed and
    deleted afterwards: the kernel writes dirty pages back once they pass a tenth of the memory,
    and a store left in the page cache would be written back during a later run, on the cores it
    measures."""
    store = folder / f"w{workers}-{repeat}.zarr"
    first = plan(prepared.index, np.arange(1), prepared.dataroot, prepared.split in TRAIN_SPLITS)[0]
    job_seconds: list[float] = []
    with local_cluster(workers) as client:
        t0 = time.perf_counter()
        client.run(start_worker, first, cfg)  # on every worker at once
        start = time.perf_counter() - t0
        started: list[float] = []  # timed from the plan on
        summary = preprocess(prepared.dataroot, prepared.split, cfg, store_path=store, prepared=prepared,
                             executor=lambda jobs, settings: execute_dask(jobs, settings, client),
                             on_start=lambda total, todo: started.append(time.perf_counter()),
                             on_result=lambda result: job_seconds.append(result.seconds))
        seconds = time.perf_counter() - started[0]
    size = VisibilityStore.open(store).bytes_per_sample()
    size["objects"] = sum(f.stat().st_size for name in (object_db.POINTS_GROUP, object_db.COUNTS_ARRAY)
                          for f in (store / name).rglob("*") if f.is_file()) / summary.samples
    t0 = time.perf_counter()
    os.sync()
    flush = time.perf_counter() - t0
    shutil.rmtree(store)
    return Run(seconds, start, flush, summary.samples, size, job_seconds, workers)


def timed_stages(jobs: list[Job], settings) -> dict[str, list[float]]:
    """Worker side: ms of each stage of run_job for each job but the first (which loads the
    kernels), the jobs' sweep files read once before (the page cache as a split's later samples
    find it)."""
    import numba

    numba.set_num_threads(1)
    for job in jobs:
        for f in job.files:
            Path(f).read_bytes()
    times: dict[str, list[float]] = {"read_ms": [], "raycast_ms": [], "objects_ms": [], "write_ms": [], "total_ms": []}
    for n, job in enumerate(jobs):
        t0 = time.perf_counter()
        sample = load_sample_sweeps(list(job.files), job.transforms, job.dts, settings.sweeps.near_radius)
        t1 = time.perf_counter()
        part = object_db.extract_objects(sample, job.boxes) if job.boxes is not None else None
        t2 = time.perf_counter()
        inst, temporal = compute_volumes(sample.points, sample.origins, settings.grid, settings.logodds, 1)
        t3 = time.perf_counter()
        open_store(settings.store, settings.run).write_sample(job.index, inst, temporal, sample.dropped, part)
        t4 = time.perf_counter()
        if n:  # in run_job's order: the crop before the raycast
            for key, seconds in zip(times, (t1 - t0, t3 - t2, t2 - t1, t4 - t3, t4 - t0), strict=True):
                times[key].append(1e3 * seconds)
    return times


def stages(prepared: Prepared, cfg, samples: int, folder: Path) -> dict[str, float]:
    """Median ms per sample of each stage of run_job, on one thread of a worker process of the
    pipeline's own cluster (its heap set as the workers' is: :data:`preprocess.WORKER_MALLOC`)."""
    times: dict[str, list[float]] = {}
    with local_cluster(1) as client:
        def executor(jobs, settings):
            times.update(client.submit(timed_stages, jobs[: samples + 1], settings, pure=False).result())
            return iter(())

        preprocess(prepared.dataroot, prepared.split, cfg, store_path=folder / "stages.zarr", executor=executor,
                   prepared=prepared)
    return {key: statistics.median(v) for key, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataroot", type=Path, default=Path("data/nuscenes"))
    parser.add_argument("--split", default="train")
    parser.add_argument("--config", default="paper")
    parser.add_argument("--samples", type=int, default=20, help="samples timed per stage")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each cluster size, alternated; the best counts")
    parser.add_argument("--json", type=Path, default=None, help="write the figures to this JSON file")
    args = parser.parse_args()
    if not args.dataroot.exists():
        sys.exit(f"{args.dataroot} not found: run `make demo` or `wysiwyg simulate --dataroot {args.dataroot}`")
    cfg = load_config(args.config)
    prepared, tables_s, index_s, version_samples = prepare_timed(args.dataroot, args.split, cfg)  # once for all runs
    rows, rates, with_start, starts, busy = [], {}, {}, [], {}
    with tempfile.TemporaryDirectory() as tmp:
        per_stage = stages(prepared, cfg, args.samples, Path(tmp))
        # alternated, 1 2 2 1 1 2 ..., and the best of each kept: the two rates then see the same
        # machine, whose speed drifts by a tenth over a minute on shared hosts, and a steady drift
        # favours neither (1 2 1 2 would give the first of every pair the faster machine)
        pair_rates: list[dict[int, float]] = []
        for repeat in range(args.repeats):
            pair_rates.append({})
            for workers in ((1, 2) if repeat % 2 == 0 else (2, 1)):
                r = run(prepared, cfg, workers, Path(tmp), repeat)
                rate = r.samples / r.seconds
                pair_rates[-1][workers] = rate
                rates[workers] = max(rates.get(workers, 0.0), rate)
                with_start[workers] = max(with_start.get(workers, 0.0), r.samples / (r.seconds + r.start))
                starts.append(r.start)
                busy.setdefault(workers, []).append(r.busy)
                rows.append((workers, r.samples, f"{r.seconds:.1f}", f"{rate:.2f}", f"{r.start:.2f}",
                             f"{r.samples / (r.seconds + r.start):.2f}", f"{100 * r.busy:.1f}",
                             f"{1e3 * statistics.median(r.job_seconds):.1f}", f"{r.flush:.1f}",
                             f"{r.size['instantaneous'] / 1e3:.0f}", f"{r.size['temporal'] / 1e3:.0f}",
                             f"{(r.size['instantaneous'] + r.size['temporal']) / 1e3:.0f}",
                             f"{r.size['objects'] / 1e3:.0f}"))
    total_kb, objects_kb = float(rows[-1][-2]), float(rows[-1][-1])
    print(f"machine: {machine()}")
    print(f"dataset: {args.dataroot} {args.split}, config {cfg.name} (grid {cfg.grid.shape}, "
          f"{cfg.sweeps.n_sweeps} previous sweeps, {cfg.logodds.clamp and 'clamped' or 'unclamped'})")
    print()
    print(table([(k.removesuffix("_ms"), f"{v:.1f}", f"{v / per_stage['raycast_ms']:.2f}")
                 for k, v in per_stage.items()], ("stage", "ms per sample", "x raycast")))
    print()
    print(table(rows, ("workers", "samples", "s", "samples/s", "worker start s", "samples/s with start",
                       "workers busy %", "ms a sample in a worker", "flush s", "KB instantaneous", "KB temporal",
                       "KB both", "KB objects")))
    print()
    pairs = [p[2] / p[1] for p in pair_rates]
    pipeline_scaling = 2 * min(busy[2]) / max(busy[1])
    print(f"scaling 1 -> 2 workers, best of {args.repeats} each: {rates[2] / rates[1]:.2f}x (target >= 1.8x); "
          f"with the workers' start: {with_start[2] / with_start[1]:.2f}x; each pair: "
          + ", ".join(f"{p:.2f}x" for p in pairs))
    print(f"the workers busy in run_job: 1 worker {100 * min(busy[1]):.1f}-{100 * max(busy[1]):.1f} %, 2 workers "
          f"{100 * min(busy[2]):.1f}-{100 * max(busy[2]):.1f} %: the pipeline's own scaling at least "
          f"{pipeline_scaling:.2f}x, the rest is each worker's speed on this machine (its ms a sample)")
    print(f"store per sample: {total_kb:.0f} KB of volumes (target <= 500 KB at the paper grid)"
          + (f", {objects_kb:.0f} KB of object database (nuScenes train, {TRAIN_SAMPLES} samples: "
             f"{TRAIN_SAMPLES * objects_kb / 1e6:.1f} GB)" if objects_kb else ""))
    index_ms = 1e3 * index_s / len(prepared.index)
    # a split's run loads the whole version's tables and indexes the split's samples: trainval is
    # two runs (train, val), its tables 34,149 samples' worth each time
    trainval_index_min = (2 * tables_s * TRAINVAL_SAMPLES / version_samples + TRAINVAL_SAMPLES * index_ms / 1e3) / 60
    print(f"before the cluster, in the client: the devkit's tables {tables_s:.1f} s ({version_samples} samples), "
          f"the index and the file checks {index_ms:.1f} ms a sample; for trainval (two runs) "
          f"{trainval_index_min:.1f} min")
    print(f"projection for nuScenes trainval ({TRAINVAL_SAMPLES} samples) on this machine, 2 workers: "
          f"{TRAINVAL_SAMPLES / rates[2] / 3600:.1f} h, {TRAINVAL_SAMPLES * total_kb / 1e6:.1f} GB")
    print(f"on 16 workers at one worker's rate each: {TRAINVAL_SAMPLES / (16 * rates[1]) / 60:.1f} min, "
          "the index aside")
    if args.json:
        figures = {**per_stage, "samples_per_s_1_worker": rates[1], "samples_per_s_2_workers": rates[2],
                   "scaling_each_pair": pairs, "pipeline_scaling": pipeline_scaling,
                   "tables_s": tables_s, "index_ms_per_sample": index_ms,
                   "trainval_index_min": trainval_index_min,
                   "objects_kb_per_sample": objects_kb,
                   "worker_start_s": statistics.median(starts), "samples_per_s_1_worker_with_start": with_start[1],
                   "samples_per_s_2_workers_with_start": with_start[2],
                   "split": args.split, "config": cfg.name, "machine": machine()}
        args.json.write_text(json.dumps(figures, indent=1) + "\n")
        print(f"figures: {args.json}")


if __name__ == "__main__":
    main()
