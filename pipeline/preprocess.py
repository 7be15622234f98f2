"""The preprocess stage: nuScenes index -> per-sample volumes -> the zarr store, on dask.

Planning is pure (:func:`plan`: which samples still need work); execution is swappable
(:func:`execute_serial` in-process, :func:`execute_dask` on a dask.distributed client). Each job
reads its sweeps from the dataroot, runs the kernels and writes its own chunks to the store, so
nothing large goes through the scheduler. On the train split the same job crops the sample's
objects for the object database. A sample is marked complete after its volumes and objects are
written, so a run killed at any moment redoes exactly the incomplete samples, and a rerun of a
finished run writes nothing.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from wysiwyg.pipeline import objects as object_db
from wysiwyg.pipeline import raycast
from wysiwyg.pipeline.config import Config, Grid, LogOddsConfig, SweepConfig
from wysiwyg.pipeline.nuscenes_index import Boxes, SampleIndex, as_text, load_index, missing_sweeps
from wysiwyg.pipeline.store import (
    BAD,
    COMPLETE,
    HIT_STEP,
    MISS_STEP,
    StoreError,
    StoreSpec,
    VisibilityStore,
    encode_clamped,
)
from wysiwyg.pipeline.sweeps import SweepError, load_sample_sweeps

TRAIN_SPLITS = ("train", "mini_train")


class PreprocessError(RuntimeError):
    """A sample that cannot be preprocessed; the message names the sample and the file."""


@dataclass(frozen=True)
class Job:
    """One sample to compute."""

    index: int
    token: str
    files: tuple[str, ...]  # absolute paths, keyframe first
    transforms: np.ndarray  # (S, 4, 4) sweep -> keyframe lidar
    dts: np.ndarray  # (S,)
    boxes: Boxes | None  # for the object database, None when not built


@dataclass(frozen=True)
class JobSettings:
    """What every job shares."""

    store: str
    grid: Grid
    sweeps: SweepConfig
    logodds: LogOddsConfig
    threads: int = 1
    run: str = ""  # one preprocess call's id: a worker opens the store once per call (open_store)


@dataclass(frozen=True)
class JobResult:
    index: int
    token: str
    status: int  # COMPLETE or BAD
    error: str
    nonfinite: int
    objects: int
    seconds: float


def plan(index: SampleIndex, todo: np.ndarray, dataroot: Path, with_objects: bool) -> list[Job]:
    """The samples of ``todo`` (indices), as jobs."""
    jobs = []
    for i in todo:
        n = int(index.sweep_count[i])
        files = tuple(str(Path(dataroot) / as_text(p)) for p in index.sweep_path[i, :n])
        jobs.append(Job(int(i), str(index.token[i]), files, index.sweep_transform[i, :n], index.sweep_dt[i, :n],
                        index.boxes(int(i)) if with_objects else None))
    return jobs


def compute_volumes(sweeps: list[np.ndarray], origins: np.ndarray, grid: Grid, logodds: LogOddsConfig,
                    threads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(instantaneous int8, temporal uint8 as stored) of one sample; sweeps keyframe first."""
    inst = raycast.instantaneous_visibility(sweeps[0], origins[0], grid, threads)
    oldest_first = sweeps[::-1], origins[::-1]
    if logodds.clamp:
        values, known = raycast.temporal_logodds(*oldest_first, grid, logodds, threads)
        return inst, encode_clamped(values, known, logodds)
    return inst, raycast.temporal_codes(*oldest_first, grid, HIT_STEP, MISS_STEP, threads)


_open_stores: dict[str, tuple[str, VisibilityStore]] = {}


def open_store(path: str, run: str = "") -> VisibilityStore:
    """The store for writing, opened once per process and preprocess call (a worker runs many
    samples into it; another call may have made the store anew at the same path)."""
    held = _open_stores.get(path)
    if held is None or held[0] != run or not run:
        held = _open_stores[path] = (run, VisibilityStore.open(Path(path), mode="r+"))
    return held[1]


def run_job(job: Job, settings: JobSettings) -> JobResult:
    """Worker side: read, compute and write one sample."""
    import numba

    start = time.perf_counter()
    numba.set_num_threads(max(1, min(settings.threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        sample = load_sample_sweeps(list(job.files), job.transforms, job.dts, settings.sweeps.near_radius)
    except SweepError as err:
        return JobResult(job.index, job.token, BAD, str(err), 0, 0, time.perf_counter() - start)
    # the crop first, while the points just read are in the cache (the raycast's volumes evict them)
    part = object_db.extract_objects(sample, job.boxes) if job.boxes is not None else None
    inst, temporal = compute_volumes(sample.points, sample.origins, settings.grid, settings.logodds, settings.threads)
    store = open_store(settings.store, settings.run)
    n_objects = int((part.num_points > 0).sum()) if part is not None else 0
    store.write_sample(job.index, inst, temporal, sample.dropped, part)
    return JobResult(job.index, job.token, COMPLETE, "", sample.dropped, n_objects, time.perf_counter() - start)


def execute_serial(jobs: Iterable[Job], settings: JobSettings) -> Iterable[JobResult]:
    for job in jobs:
        yield run_job(job, settings)


def run_jobs(jobs: list[Job], settings: JobSettings) -> list[JobResult]:
    """Worker side: several samples in one task (each is still marked complete on its own)."""
    return [run_job(job, settings) for job in jobs]


def guided_chunks(jobs: list[Job], threads: int, in_flight: int, largest: int = 8) -> Iterator[list[Job]]:
    """The jobs in consecutive chunks, as OpenMP's guided schedule sizes them: a share of what is
    left, at most ``largest``, so the tasks are few while there is much to do and single samples
    at the end, where a large chunk would keep one worker busy while the others idle."""
    start = 0
    while start < len(jobs):
        size = max(1, min(largest, (len(jobs) - start) // (2 * threads * in_flight)))
        yield jobs[start:start + size]
        start += size


def execute_dask(jobs: list[Job], settings: JobSettings, client, per_thread: int = 2) -> Iterable[JobResult]:
    """Runs the jobs on a dask.distributed client, yielding results as they finish.

    The jobs travel in chunks of up to 8 samples (:func:`guided_chunks`): a task costs the
    scheduler and the worker a few ms of CPU, which on a machine whose every core runs a worker is
    taken from the raycasts. At most ``per_thread`` chunks per worker thread are in flight: the
    scheduler never holds the whole split's records (tens of MB on trainval), and a stopped run
    leaves little queued work.
    """
    from distributed import as_completed

    threads = sum(client.nthreads().values()) or 1
    chunks = guided_chunks(jobs, threads, per_thread)

    def submit(n: int) -> list:
        return [client.submit(run_jobs, chunk, settings, pure=False) for chunk in itertools.islice(chunks, n)]

    running = as_completed(submit(per_thread * threads))
    try:
        for future in running:
            results = future.result()
            running.update(submit(1))
            yield from results
    finally:
        client.cancel(list(running.futures))


# dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, which also turns off glibc's
# sliding mmap threshold: then every array over 128 kB (a sample allocates tens of them, the
# volumes 5 MB each) is a fresh mmap whose pages fault in on first touch, a third of a worker's
# time. Arrays up to 32 MB come from the heap instead, and free heap above 64 MB still goes back
# to the system. A variable set in the environment wins.
WORKER_MALLOC = {"MALLOC_MMAP_THRESHOLD_": 32 << 20, "MALLOC_TRIM_THRESHOLD_": 64 << 20}

# dask's periodic work, at intervals for long CPU-bound tasks: the workers' stack sampler (every
# 10 ms), the event loops' tick (20 ms), the nannies' memory poll (100 ms) and the system monitor
# (500 ms) take a tenth of a core on a machine of two workers, all of it from the raycasts.
# Figures: bench/README.md.
QUIET_CLUSTER = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "500ms",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
}


@contextlib.contextmanager
def local_cluster(workers: int) -> Iterator:
    """A client of a local dask cluster of ``workers`` single-threaded worker processes, set up
    for long CPU-bound tasks (:data:`WORKER_MALLOC`, :data:`QUIET_CLUSTER`)."""
    import dask
    from distributed import Client, LocalCluster

    settings = {**QUIET_CLUSTER, **{f"distributed.nanny.pre-spawn-environ.{k}": v for k, v in WORKER_MALLOC.items()}}
    environ = dict(os.environ)
    with dask.config.set(settings), LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                 dashboard_address=":0", silence_logs=logging.ERROR) as cluster, \
            Client(cluster) as client:
        client.wait_for_workers(workers)
        # the nannies set the workers' variables in this process's environment too, and leave them
        # there (a nanny restarting a worker sets them again)
        for name in set(os.environ) - set(environ):
            del os.environ[name]
        os.environ.update(environ)
        yield client


@dataclass(frozen=True)
class PreprocessSummary:
    store: Path
    version: str
    split: str
    samples: int
    computed: int
    skipped_bad: dict[str, str]
    nonfinite: int
    objects: int
    seconds: float


def open_or_create(store_path: Path, spec: StoreSpec, index: SampleIndex, overwrite: bool) -> VisibilityStore:
    """Resumes a compatible store, or creates one; refuses a store made otherwise."""
    if store_path.exists() and not overwrite:
        store = VisibilityStore.open(store_path, mode="r+")
        store.check_compatible(spec)
        if list(store.index.token) != list(index.token):
            raise StoreError(f"{store_path} indexes other samples than {spec.dataroot} now holds; "
                             "pass --overwrite to rebuild it")
        return store
    return VisibilityStore.create(store_path, spec, index)


def default_store_path(version: str, split: str, config_name: str) -> Path:
    return Path("cache") / f"{version}-{split}-{config_name}.zarr"


@dataclass(frozen=True)
class Prepared:
    """A split checked and indexed, ready to run: the checks that need no cluster."""

    dataroot: Path
    version: str
    split: str  # the devkit's split name
    index: SampleIndex


def prepare(dataroot: Path, split: str, cfg: Config, version: str | None = None, skip_bad: bool = False) -> Prepared:
    """Checks the dataroot (the version's tables, its maps, every sweep file the split needs) and
    indexes the split; a missing sweep file stops it unless ``skip_bad`` (then its sample is
    recorded as bad when it runs)."""
    dataroot = Path(dataroot).resolve()
    version, split_name, index = load_index(dataroot, version, split, cfg.sweeps.n_sweeps)
    missing = missing_sweeps(index, dataroot)
    if missing and not skip_bad:
        i, path = missing[0]
        raise PreprocessError(
            f"{len(missing)} of the sweep files the {split_name} split needs are missing under {dataroot} (first: "
            f"sample {index.token[i]}: {path}). Unpack the LiDAR blobs of the nuScenes download (the *_blobs.tgz "
            "archives hold samples/ and sweeps/) there, or pass --skip-bad to record such samples and go on")
    return Prepared(dataroot, version, split_name, index)


def preprocess(dataroot: Path, split: str, cfg: Config, store_path: Path | None = None, version: str | None = None,
               executor: Callable[[list[Job], JobSettings], Iterable[JobResult]] = execute_serial,
               skip_bad: bool = False, overwrite: bool = False, objects: bool = True,
               on_start: Callable[[int, int], None] | None = None,
               on_result: Callable[[JobResult], None] | None = None, prepared: Prepared | None = None
               ) -> PreprocessSummary:
    """Index the split, plan the missing samples, run them.

    The samples to run are the incomplete ones, and complete ones whose object points were
    removed from the store (so a damaged database is rebuilt, never trained on silently).
    """
    start = time.perf_counter()
    p = prepared or prepare(dataroot, split, cfg, version, skip_bad)
    dataroot, version, split_name, index = p.dataroot, p.version, p.split, p.index
    store_path = Path(store_path or default_store_path(version, split_name, cfg.name))
    with_objects = objects and split_name in TRAIN_SPLITS
    spec = StoreSpec(cfg.grid, cfg.sweeps, cfg.logodds, str(dataroot), version, split_name, with_objects,
                     cfg.name)
    store = open_or_create(store_path, spec, index, overwrite)
    status = store.status()
    todo = np.flatnonzero(status != COMPLETE)
    if with_objects:
        lost = object_db.missing_samples(object_db.read_counts(store.group, store_path), store_path,
                                         np.flatnonzero(status == COMPLETE))
        todo = np.union1d(todo, lost).astype(np.int64)
    jobs = plan(index, todo, dataroot, with_objects)
    if on_start:
        on_start(len(index), len(jobs))
    settings = JobSettings(str(store_path.resolve()), cfg.grid, cfg.sweeps, cfg.logodds, run=uuid.uuid4().hex)
    bad: dict[str, str] = {}
    for result in executor(jobs, settings):
        if result.status == BAD:
            if not skip_bad:
                raise PreprocessError(f"sample {result.token} (#{result.index}): {result.error}. "
                                      "Fix the file, or pass --skip-bad to record such samples and go on")
            store.mark_bad(result.index)
            bad[result.token] = result.error
        if on_result:
            on_result(result)
    if bad:
        store.record_bad(bad)
    n_objects = 0
    if with_objects:
        n_objects = int((object_db.read_counts(store.group, store_path)[store.status() == COMPLETE] > 0).sum())
    return PreprocessSummary(store_path, version, split_name, len(index), len(jobs),
                             dict(store.group.attrs.get("bad_samples", {})),
                             int(store.nonfinite().sum()), n_objects, time.perf_counter() - start)
