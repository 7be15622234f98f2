"""The preprocess stage: index, store round trip, resume after kill -9, bad input, dask, inspect."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st
from wysiwyg.cli.main import cli
from wysiwyg.pipeline import raycast
from wysiwyg.pipeline.config import LogOddsConfig, load_config
from wysiwyg.pipeline.nuscenes_index import as_text
from wysiwyg.pipeline.objects import ROWS_PER_CHUNK, ObjectDatabaseError, open_objects, points_in_box
from wysiwyg.pipeline.preprocess import (
    WORKER_MALLOC,
    compute_volumes,
    execute_dask,
    guided_chunks,
    local_cluster,
    preprocess,
)
from wysiwyg.pipeline.simulate.writer import simulate_dataset
from wysiwyg.pipeline.store import BAD, COMPLETE, StoreError, VisibilityStore
from wysiwyg.pipeline.sweeps import drop_near_sensor, load_sweep, read_sample

TINY = load_config("tiny")


@pytest.fixture(scope="module")
def train_store(tiny_train_store: Path) -> Path:
    return tiny_train_store


@pytest.fixture()
def small_dataroot(tmp_path: Path) -> Path:
    """Two short scenes of its own, for tests that damage files."""
    root = tmp_path / "small"
    simulate_dataset(root, "v1.0-trainval", seed=5, n_scenes=2, duration=2.0)
    return root


def _sample_inputs(store: VisibilityStore, i: int):
    sample = read_sample(store.index, i, store.spec.dataroot, store.spec.sweeps.near_radius)
    return sample.points, sample.origins


def test_index_matches_the_devkit(train_store: Path, mini_nusc) -> None:
    from nuscenes.eval.detection.utils import category_to_detection_name

    store = VisibilityStore.open(train_store)
    index = store.index
    assert store.spec.split == "mini_train" and len(index) == 32
    assert (index.sweep_count == 11).all()  # the keyframe and 10 previous sweeps
    np.testing.assert_allclose(index.sweep_transform[:, 0], np.tile(np.eye(4), (32, 1, 1)), atol=1e-9)
    assert (index.sweep_dt[:, 0] == 0).all() and (np.diff(index.sweep_dt, axis=1) > 0).all()
    # every box is the devkit's get_sample_data box to the last bit (the index redoes its steps
    # without its per-box overhead), in its order, less the boxes of no detection class
    for i in range(len(index)):
        _, boxes, _ = mini_nusc.get_sample_data(mini_nusc.get("sample", index.token[i])["data"]["LIDAR_TOP"])
        kept = [b for b in boxes if category_to_detection_name(b.name) is not None]
        mine = index.boxes(i)
        assert [as_text(t) for t in mine.token] == [b.token for b in kept]
        for row, box in zip(mine.box, kept, strict=True):
            assert row.tolist() == [*box.center, *box.wlh, box.orientation.yaw_pitch_roll[0]]
    # the strings that grow with the dataset are held as ASCII bytes, a quarter of numpy's str
    assert {a.dtype.kind for a in (index.boxes_all.token, index.boxes_all.attribute, index.sweep_path)} == {"S"}


def test_store_round_trips_the_kernels_output(train_store: Path) -> None:
    store = VisibilityStore.open(train_store)
    assert (store.status() == COMPLETE).all()
    for i in (0, 17):
        sweeps, origins = _sample_inputs(store, i)
        inst, temporal = compute_volumes(sweeps, origins, TINY.grid, TINY.logodds)
        np.testing.assert_array_equal(store.instantaneous(i), inst)
        np.testing.assert_array_equal(store.temporal_raw(i), temporal)
        counts = raycast.temporal_counts(sweeps, origins, TINY.grid)
        np.testing.assert_array_equal(store.logodds(i), counts.logodds(TINY.logodds))  # lossless
        np.testing.assert_array_equal(store.known(i), counts.known)


def test_readable_with_zarr_alone(train_store: Path, mini_nusc) -> None:
    """The five-line example of data/README.md, looking up a token taken from the devkit."""
    scene = next(s for s in mini_nusc.scene if s["name"] == VisibilityStore.open(train_store).index.scene[-1])
    token = mini_nusc.get("sample", scene["first_sample_token"])["next"]  # the scene's second keyframe
    root = zarr.open_group(str(train_store), mode="r")
    i = list(root["index/token"][:]).index(token)
    inst = root["instantaneous"][i]
    t = root["temporal"][i]
    hits, misses = t >> 4, t & 15
    logodds = hits * root.attrs["logodds"]["hit"] + misses * root.attrs["logodds"]["miss"]
    # the volume of that sample's own keyframe file, read through the devkit
    lidar = mini_nusc.get("sample_data", mini_nusc.get("sample", token)["data"]["LIDAR_TOP"])
    points = drop_near_sensor(load_sweep(Path(mini_nusc.dataroot) / lidar["filename"]), 1.0)
    np.testing.assert_array_equal(inst, raycast.instantaneous_visibility(points, np.zeros(3), TINY.grid))
    store = VisibilityStore.open(train_store)
    np.testing.assert_allclose(logodds, store.logodds(i), atol=1e-5)


def test_clamped_store_is_within_its_stated_bound(mini_dataroot: Path, tmp_path: Path) -> None:
    from dataclasses import replace

    cfg = replace(TINY, logodds=LogOddsConfig(clamp=True))
    path = tmp_path / "clamped.zarr"
    preprocess(mini_dataroot, "val", cfg, store_path=path)
    store = VisibilityStore.open(path)
    assert store.group.attrs["temporal_encoding"] == "quantized"
    sweeps, origins = _sample_inputs(store, 2)
    exact, known = raycast.temporal_logodds(sweeps[::-1], origins[::-1], cfg.grid, cfg.logodds)
    bound = (cfg.logodds.clamp_max - cfg.logodds.clamp_min) / 508 + 1e-6
    np.testing.assert_array_equal(store.known(2), known)
    assert np.abs(store.logodds(2)[known] - exact[known]).max() <= bound


def test_same_inputs_give_identical_arrays(train_store: Path, mini_dataroot: Path, tmp_path: Path) -> None:
    again = tmp_path / "again.zarr"
    preprocess(mini_dataroot, "train", TINY, store_path=again)
    _assert_same_store(train_store, again)


def _assert_same_store(a: Path, b: Path) -> None:
    ga, gb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    for name in ("instantaneous", "temporal", "status", "nonfinite", "index/token", "index/box", "object_points"):
        np.testing.assert_array_equal(ga[name][...], gb[name][...], err_msg=name)
    assert sorted(ga["objects"].array_keys()) == sorted(gb["objects"].array_keys())
    for name in ga["objects"].array_keys():
        np.testing.assert_array_equal(ga["objects"][name][...], gb["objects"][name][...], err_msg=name)


def _checksums(path: Path) -> dict[str, str]:
    import hashlib

    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def test_a_rerun_of_a_finished_store_changes_no_byte(train_store: Path, mini_dataroot: Path, tmp_path: Path) -> None:
    path = tmp_path / "rerun.zarr"
    shutil.copytree(train_store, path)
    before = _checksums(path)
    res = CliRunner().invoke(cli, ["preprocess", "--split", "train", "--workers", "0", "--dataroot",
                                   str(mini_dataroot), "--config", "tiny", "--store", str(path), "--quiet"])
    assert res.exit_code == 0, res.output
    assert "32 of 32 samples already in the store" in res.output and " 0 computed now" in res.output
    assert _checksums(path) == before
    # on dask too, without starting a cluster for nothing
    res = CliRunner().invoke(cli, ["preprocess", "--split", "train", "--workers", "2", "--dataroot",
                                   str(mini_dataroot), "--config", "tiny", "--store", str(path), "--quiet"])
    assert res.exit_code == 0 and " 0 computed now" in res.output and "dask dashboard" not in res.output, res.output
    assert _checksums(path) == before
    store = VisibilityStore.open(path)
    db = open_objects(store.group, store.index, np.arange(32), path, "x")
    assert len(db) > 100 and f"object database: {len(db)} objects" in res.output


def test_lost_object_points_are_refused_then_rebuilt(train_store: Path, mini_dataroot: Path, tmp_path: Path) -> None:
    path = tmp_path / "damaged.zarr"
    shutil.copytree(train_store, path)
    store = VisibilityStore.open(path)
    victim = int(np.flatnonzero(store.group["object_points"][...].sum(axis=1) > 0)[7])
    shutil.rmtree(path / "objects" / str(victim))
    with pytest.raises(ObjectDatabaseError, match=f"objects/{victim}.*wysiwyg preprocess --split mini_train"):
        open_objects(store.group, store.index, np.arange(32), path, store.rebuild_command())
    summary = preprocess(mini_dataroot, "train", TINY, store_path=path)
    assert summary.computed == 1
    _assert_same_store(train_store, path)


def test_a_store_without_objects_is_refused_for_pasting(mini_dataroot: Path, tmp_path: Path) -> None:
    from wysiwyg.model.dataset import StoreDataset

    path = tmp_path / "no-objects.zarr"
    summary = preprocess(mini_dataroot, "train", TINY, store_path=path, objects=False)
    assert summary.objects == 0
    with pytest.raises(StoreError, match="--no-objects.*wysiwyg preprocess --split mini_train .*--overwrite"):
        StoreDataset(path, TINY, train=True, augment_mode="drilling")
    assert len(StoreDataset(path, TINY, train=True, augment_mode="none")) == 32
    # and resuming it asking for objects is refused, not half-built
    with pytest.raises(StoreError, match="objects.*--overwrite"):
        preprocess(mini_dataroot, "train", TINY, store_path=path)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "from wysiwyg.cli.main import cli; cli()", *args]


def test_kill9_then_resume_equals_an_uninterrupted_run(train_store: Path, mini_dataroot: Path, tmp_path: Path) -> None:
    path = tmp_path / "killed.zarr"
    args = _cli("preprocess", "--split", "train", "--workers", "2", "--dataroot", str(mini_dataroot),
                "--config", "tiny", "--store", str(path), "--quiet")
    proc = subprocess.Popen(args, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    done = 0
    while time.time() < deadline:
        time.sleep(0.2)
        try:
            done = int((zarr.open_group(str(path), mode="r")["status"][...] == COMPLETE).sum())
        except Exception:  # the store is not created yet
            continue
        if done >= 3:
            break
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 3 <= done < 32, f"could not stop the run midway ({done} samples done)"
    status = zarr.open_group(str(path), mode="r")["status"][...]
    assert (status == COMPLETE).sum() < 32
    res = subprocess.run(_cli("preprocess", "--split", "train", "--workers", "0", "--dataroot", str(mini_dataroot),
                              "--config", "tiny", "--store", str(path), "--quiet"),
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "resuming" in res.stdout
    computed = int(res.stdout.split(" computed now")[0].rsplit(" ", 1)[1])
    assert computed == 32 - int((status == COMPLETE).sum())  # only the incomplete samples
    _assert_same_store(train_store, path)


def test_a_store_of_another_grid_is_refused(train_store: Path, mini_dataroot: Path) -> None:
    from dataclasses import replace

    from wysiwyg.pipeline.config import Grid

    other = replace(TINY, grid=Grid(x_min=-16, x_max=16, y_min=-16, y_max=16, z_min=-4, z_max=2, voxel=0.5))
    with pytest.raises(StoreError, match="grid.*--overwrite"):
        preprocess(mini_dataroot, "train", other, store_path=train_store)


def test_bad_input_names_the_sample_and_the_file(small_dataroot: Path, tmp_path: Path) -> None:
    sweep_files = sorted((small_dataroot / "sweeps" / "LIDAR_TOP").glob("*.pcd.bin"))
    truncated, missing = sweep_files[2], sweep_files[36]  # of the first (train) scene
    truncated.write_bytes(truncated.read_bytes()[:1001])
    missing.unlink()
    runner = CliRunner()
    args = ["preprocess", "--split", "val", "--workers", "0", "--dataroot", str(small_dataroot),
            "--config", "tiny", "--store", str(tmp_path / "s.zarr"), "--quiet"]
    args_train = [*args]
    args_train[2] = "train"
    res = runner.invoke(cli, args_train)
    assert res.exit_code == 1
    assert "sample " in res.output and (truncated.name in res.output or missing.name in res.output)
    assert "--skip-bad" in res.output
    res = runner.invoke(cli, [*args_train, "--skip-bad"])
    assert res.exit_code == 0, res.output
    store = VisibilityStore.open(tmp_path / "s.zarr")
    status = store.status()
    assert (status == BAD).sum() >= 1 and (status == COMPLETE).sum() >= 1
    reasons = store.group.attrs["bad_samples"]
    assert any(truncated.name in r or missing.name in r for r in reasons.values())


def test_non_finite_points_are_dropped_and_counted(small_dataroot: Path, tmp_path: Path) -> None:
    key = sorted((small_dataroot / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))[3]  # no later sample reads it
    pts = np.fromfile(key, np.float32).reshape(-1, 5)
    pts[:7, 0] = np.nan
    pts[7:9, 2] = np.inf
    pts.tofile(key)
    summary = preprocess(small_dataroot, "train", TINY, store_path=tmp_path / "nf.zarr", objects=False)
    assert summary.nonfinite == 9 and not summary.skipped_bad


def test_external_scheduler(mini_dataroot: Path, tmp_path: Path) -> None:
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0") as cluster:
        res = CliRunner().invoke(cli, ["preprocess", "--split", "val", "--scheduler", cluster.scheduler_address,
                                       "--dataroot", str(mini_dataroot), "--config", "tiny",
                                       "--store", str(tmp_path / "ext.zarr"), "--quiet"])
    assert res.exit_code == 0, res.output
    assert "dask dashboard" in res.output and "8 computed now" in res.output
    assert (VisibilityStore.open(tmp_path / "ext.zarr").status() == COMPLETE).all()


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 400), st.integers(1, 16), st.integers(1, 4), st.integers(1, 10))
def test_guided_chunks_cover_the_jobs_in_order_and_shrink_to_single_samples(
        n: int, threads: int, in_flight: int, largest: int) -> None:
    chunks = list(guided_chunks(list(range(n)), threads, in_flight, largest))
    assert [j for chunk in chunks for j in chunk] == list(range(n))
    sizes = [len(c) for c in chunks]
    assert all(1 <= k <= largest for k in sizes)
    assert sizes == sorted(sizes, reverse=True)
    left = n
    for k in sizes:  # single samples once fewer than two rounds of chunks are left
        assert k == 1 or left >= 2 * threads * in_flight
        left -= k


def test_the_local_cluster_runs_chunks_with_the_heap_settings(train_store: Path, mini_dataroot: Path,
                                                              tmp_path: Path, monkeypatch) -> None:
    import dask

    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "12345")  # the environment wins over ours

    def worker_settings() -> tuple:
        names = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
        return tuple(os.environ.get(k) for k in names), dask.config.get("distributed.worker.profile.enabled")

    with local_cluster(2) as client:
        assert len(client.nthreads()) == 2
        for environ, profiled in client.run(worker_settings).values():
            assert environ == (str(WORKER_MALLOC["MALLOC_MMAP_THRESHOLD_"]), "12345") and not profiled
        assert "MALLOC_MMAP_THRESHOLD_" not in os.environ  # this process's environment is left as it was
        path = tmp_path / "chunked.zarr"
        summary = preprocess(mini_dataroot, "train", TINY, store_path=path,
                             executor=lambda jobs, s: execute_dask(jobs, s, client))
    assert summary.computed == 32
    _assert_same_store(train_store, path)


def test_object_database(train_store: Path) -> None:
    store = VisibilityStore.open(train_store)
    db = open_objects(store.group, store.index, np.arange(32), train_store, "x")
    assert len(db) > 100
    assert (db.num_points >= 1).all()
    assert set(np.unique(db.label)) >= {0, 5}  # cars and pedestrians at least
    index = store.index
    multi_sweep = 0
    for k in range(0, len(db), 37):
        i = int(db.sample[k])
        row = int(np.flatnonzero(index.boxes(i).token.astype(str) == db.token(k))[0])
        np.testing.assert_array_equal(db.box(k), index.boxes(i).box[row])  # the index's own box
        pts = db.object_points(k)
        assert len(pts) == db.num_points[k]
        moving = np.hypot(*np.nan_to_num(db.velocity(k))) > 0.5
        if not moving:
            # exactly the points of the sample's sweeps inside its box
            sweeps, _ = _sample_inputs(store, i)
            merged = np.concatenate(sweeps)
            np.testing.assert_array_equal(pts, merged[points_in_box(merged, db.box(k))].astype(np.float32))
        multi_sweep += len(np.unique(pts[:, 4])) > 1
    assert multi_sweep > 0


def test_object_points_read_from_the_chunk_files_equal_zarrs_reads(train_store: Path, tmp_path: Path) -> None:
    """The database reads the chunk files of the arrays in write_sample's layout itself (their
    byte ranges, uncompressed) and those of stores written before it (zstd chunks, decoded):
    every object equals zarr's read of its rows, across chunk boundaries too; an array in another
    layout (here one sample's, rewritten with other chunks) is read through zarr."""
    copy = tmp_path / "copy.zarr"
    shutil.copytree(train_store, copy)
    group = zarr.open_group(str(copy), mode="r+")
    with_points = np.flatnonzero(group["object_points"][...].sum(axis=1) > 0)
    other, older = int(with_points[3]), int(with_points[1])
    for i, chunks, compressors in ((other, (1000, 5), None), (older, (ROWS_PER_CHUNK, 5), "auto")):
        points = group["objects"][str(i)][...]
        group["objects"].create_array(str(i), shape=points.shape, dtype="float32", chunks=chunks,
                                      compressors=compressors, overwrite=True)[...] = points
    assert zarr.open_array(str(copy / "objects" / str(older)), mode="r").compressors[0].to_dict()["name"] == "zstd"
    store = VisibilityStore.open(copy)
    db = open_objects(store.group, store.index, np.arange(len(store)), copy, "x")
    ks = np.flatnonzero(db.sample <= other)
    crossing = 0
    arrays = {}
    for k, got in zip(ks, db.points_of(ks), strict=True):
        i, start, n = int(db.sample[k]), int(db.start[k]), int(db.num_points[k])
        arrays.setdefault(i, zarr.open_array(str(copy / "objects" / str(i)), mode="r"))
        assert got.dtype == np.float32 and got.flags.c_contiguous
        np.testing.assert_array_equal(got, arrays[i][start:start + n])
        crossing += start // ROWS_PER_CHUNK != (start + n - 1) // ROWS_PER_CHUNK
    assert crossing > 0
    assert db._direct[other] is None and db._direct[older] == "zstd"
    assert [db._direct[i] for i in arrays].count("raw") == len(arrays) - 2
    (copy / "objects" / str(int(with_points[0])) / "c" / "0" / "0").write_bytes(b"short")
    db.forget_open_arrays()
    with pytest.raises(ObjectDatabaseError, match="damaged"):
        db.points_of(np.flatnonzero(db.sample == with_points[0])[:1])


def test_inspect_writes_pictures_and_refuses_bad_tokens(train_store: Path, tmp_path: Path) -> None:
    store = VisibilityStore.open(train_store)
    token = str(store.index.token[4])
    runner = CliRunner()
    res = runner.invoke(cli, ["inspect", token[:10], "--store", str(train_store), "--out", str(tmp_path / "i")])
    assert res.exit_code == 0, res.output
    for name in ("instantaneous.png", "temporal.png", "bev.png"):
        assert (tmp_path / "i" / name).read_bytes()[:4] == b"\x89PNG"
    summary = (tmp_path / "i" / "summary.txt").read_text()
    assert token in summary and "occupied" in summary and "log-odds range" in summary
    bad = runner.invoke(cli, ["inspect", "nonexistent", "--store", str(train_store)])
    assert bad.exit_code == 1 and "nearest tokens" in bad.output
    missing = runner.invoke(cli, ["inspect", token, "--store", str(tmp_path / "none.zarr")])
    assert missing.exit_code == 1 and "wysiwyg preprocess" in missing.output
    high = runner.invoke(cli, ["inspect", token, "--store", str(train_store), "--z", "9"])
    assert high.exit_code == 2 and "outside the grid" in high.output


def test_unknown_dataroot_says_how_to_make_one(tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["preprocess", "--dataroot", str(tmp_path), "--workers", "0"])
    assert res.exit_code == 1 and "wysiwyg simulate" in res.output
    shutil.rmtree(tmp_path, ignore_errors=True)


def test_the_dataroot_is_checked_before_any_cluster_starts(small_dataroot: Path, tmp_path: Path) -> None:
    import json

    def run() -> str:
        res = CliRunner().invoke(cli, ["preprocess", "--split", "train", "--workers", "2", "--dataroot",
                                       str(small_dataroot), "--config", "tiny", "--store", str(tmp_path / "s.zarr"),
                                       "--quiet"])
        assert res.exit_code == 1 and "dask dashboard" not in res.output, res.output
        assert not (tmp_path / "s.zarr").exists()
        return res.output

    tables = small_dataroot / "v1.0-trainval"
    (tables / "instance.json").rename(tmp_path / "instance.json")
    out = run()
    assert "lacks instance.json" in out and "nuscenes.org" in out
    (tmp_path / "instance.json").rename(tables / "instance.json")
    picture = small_dataroot / json.loads((tables / "map.json").read_text())[0]["filename"]
    picture.rename(tmp_path / "map.png")
    assert picture.name in run()
    (tmp_path / "map.png").rename(picture)
    sweep = sorted((small_dataroot / "sweeps" / "LIDAR_TOP").glob("*.pcd.bin"))[5]
    sweep.unlink()
    out = run()
    assert "sweep files the train split needs are missing" in out and sweep.name in out and "--skip-bad" in out


def test_the_probability_table_equals_the_float_path(train_store: Path, mini_dataroot: Path, tmp_path: Path) -> None:
    """P(occupied) by one lookup of the stored code equals sigmoid of the decoded log-odds, bit
    for bit, for the counts and the quantized encodings."""
    from dataclasses import replace

    from wysiwyg.pipeline.store import decode_logodds, probability_table

    store = VisibilityStore.open(train_store)
    for i in (0, 9):
        expected = (1.0 / (1.0 + np.exp(-store.logodds(i)))).astype(np.float32)
        np.testing.assert_array_equal(store.probability(i), expected)
    clamped = replace(TINY.logodds, clamp=True)
    codes = np.arange(256, dtype=np.uint8)
    np.testing.assert_array_equal(probability_table(clamped),
                                  (1.0 / (1.0 + np.exp(-decode_logodds(codes, clamped)))).astype(np.float32))
    assert probability_table(TINY.logodds)[0] == 0.5 and probability_table(clamped)[0] == 0.5
