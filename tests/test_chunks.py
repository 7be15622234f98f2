"""The store's writes straight to the chunk files leave the bytes zarr's own writes leave."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st
from wysiwyg.pipeline import objects
from wysiwyg.pipeline import store as store_module
from wysiwyg.pipeline.chunks import FILL_BLOCK, _all_fill
from wysiwyg.pipeline.store import BAD, COMPLETE, VisibilityStore


def zarr_write(path: Path, i: int, inst, temporal, nonfinite: int, part: objects.SampleObjects) -> None:
    """The reference: the same sample written through zarr's __setitem__."""
    root = zarr.open_group(str(path), mode="r+")
    if len(part.points):
        arr = root[objects.POINTS_GROUP].create_array(str(i), shape=part.points.shape, dtype="float32",
                                                      chunks=(objects.ROWS_PER_CHUNK, 5), compressors=None,
                                                      overwrite=True)
        arr[...] = part.points
    root[objects.COUNTS_ARRAY][i, :len(part.num_points)] = part.num_points
    root["instantaneous"][i] = inst
    root["temporal"][i] = temporal
    root["nonfinite"][i] = nonfinite
    root["status"][i] = COMPLETE


def new_store(source: Path, path: Path) -> VisibilityStore:
    """A new empty store at ``path`` of the split the store at ``source`` holds, as preprocess
    makes one, open for writing."""
    like = VisibilityStore.open(source)
    VisibilityStore.create(path, like.spec, like.index)
    return VisibilityStore.open(path, mode="r+")


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_direct_chunk_writes_equal_zarrs_bytes(tiny_train_store: Path, tmp_path: Path) -> None:
    ours, theirs = tmp_path / "ours.zarr", tmp_path / "theirs.zarr"
    store = new_store(tiny_train_store, ours)
    new_store(tiny_train_store, theirs)
    shape = store.spec.grid.shape
    max_boxes = zarr.open_group(str(ours))[objects.COUNTS_ARRAY].shape[1]
    rng = np.random.default_rng(0)
    cases = [  # an ordinary sample, one whose points span chunks with a partial edge, an empty one
        (3, rng.integers(-1, 2, shape).astype(np.int8), rng.integers(0, 256, shape).astype(np.uint8), 5,
         np.array([7, 0, 12][:max_boxes], np.int32)),
        (5, rng.integers(-1, 2, shape).astype(np.int8), rng.integers(0, 256, shape).astype(np.uint8), 0,
         np.array([objects.ROWS_PER_CHUNK + 17, 3][:max_boxes], np.int32)),
        (6, np.zeros(shape, np.int8), np.zeros(shape, np.uint8), 0, np.zeros(2, np.int32)),
        # all the fill value but the last voxel: a chunk file all the same
        (7, np.zeros(shape, np.int8), np.eye(1, int(np.prod(shape)), int(np.prod(shape)) - 1, np.uint8).reshape(shape),
         0, np.zeros(2, np.int32)),
        # sample 5 written again, smaller (a rebuilt database): its old chunks go, as zarr's overwrite
        (5, rng.integers(-1, 2, shape).astype(np.int8), rng.integers(0, 256, shape).astype(np.uint8), 1,
         np.array([9, 0][:max_boxes], np.int32)),
    ]
    for i, inst, temporal, nonfinite, counts in cases:
        points = rng.normal(0, 10, (int(counts.sum()), 5)).astype(np.float32)
        part = objects.SampleObjects(points, counts)
        store.write_sample(i, inst, temporal, nonfinite, part)
        zarr_write(theirs, i, inst, temporal, nonfinite, part)
    mine, reference = files(ours), files(theirs)
    assert sorted(mine) == sorted(reference)
    assert [k for k in mine if mine[k] != reference[k]] == []
    again = VisibilityStore.open(ours)
    np.testing.assert_array_equal(again.instantaneous(3), cases[0][1])
    assert again.status()[[3, 5, 6]].tolist() == [COMPLETE] * 3
    assert again.group[objects.POINTS_GROUP]["5"].shape == (9, 5) and not (ours / "objects" / "5" / "c" / "1").exists()


def test_the_per_sample_records_read_directly_equal_zarrs_reads(tiny_train_store: Path, tmp_path: Path) -> None:
    from wysiwyg.pipeline.chunks import read_rows

    path = tmp_path / "records.zarr"
    store = new_store(tiny_train_store, path)
    shape = store.spec.grid.shape
    empty = objects.SampleObjects(np.zeros((0, 5), np.float32), np.zeros(0, np.int32))
    store.write_sample(2, np.zeros(shape, np.int8), np.zeros(shape, np.uint8), 7, empty)
    store.mark_bad(4)  # through zarr; the other samples were never written (the fill value)
    root = zarr.open_group(str(path))
    for name in ("status", "nonfinite", objects.COUNTS_ARRAY, "index/sweep_count"):
        np.testing.assert_array_equal(read_rows(root[name], path / name), root[name][...], err_msg=name)
    assert store.status()[[2, 4, 5]].tolist() == [COMPLETE, BAD, 0] and store.nonfinite()[2] == 7
    # an array chunked otherwise is read through zarr
    other = root.create_array("other", shape=(10, 3), dtype="int32", chunks=(4, 3))
    other[...] = np.arange(30).reshape(10, 3)
    np.testing.assert_array_equal(read_rows(other, path / "other"), np.arange(30).reshape(10, 3))


def test_a_sample_written_again_is_not_complete_until_its_last_chunk(tiny_train_store: Path, tmp_path: Path,
                                                                      monkeypatch) -> None:
    """A task retried after its worker died writes its finished samples again; a kill in the
    middle of such a rewrite must leave the sample to be redone, not marked complete."""
    from wysiwyg.pipeline.store import PENDING

    path = tmp_path / "rewrite.zarr"
    store = new_store(tiny_train_store, path)
    shape = store.spec.grid.shape
    part = objects.SampleObjects(np.ones((9, 5), np.float32), np.array([9], np.int32))
    store.write_sample(1, np.ones(shape, np.int8), np.ones(shape, np.uint8), 0, part)
    assert store.status()[1] == COMPLETE

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(objects, "write_sample", killed)  # the rewrite stops inside the objects' write
    with pytest.raises(KeyboardInterrupt):
        store.write_sample(1, np.ones(shape, np.int8), np.ones(shape, np.uint8), 0, part)
    assert store.status()[1] == PENDING


def test_a_write_killed_midway_leaves_no_cut_chunk(tiny_train_store: Path, tmp_path: Path, monkeypatch) -> None:
    """A chunk's file is whole or absent: a write stopped halfway (here, by a raise after half the
    bytes) leaves the old chunk, and the records still read (a cut zstd chunk would not decode)."""
    from wysiwyg.pipeline.chunks import write_chunk

    path = tmp_path / "cut.zarr"
    store = new_store(tiny_train_store, path)
    shape = store.spec.grid.shape
    part = objects.SampleObjects(np.ones((9, 5), np.float32), np.array([9], np.int32))
    store.write_sample(1, np.ones(shape, np.int8), np.ones(shape, np.uint8), 3, part)
    whole = Path.write_bytes

    def cut(self, data):
        data = bytes(memoryview(data).cast("B"))
        whole(self, data[: len(data) // 2])
        raise KeyboardInterrupt

    monkeypatch.setattr(Path, "write_bytes", cut)
    for name, value in (("nonfinite", np.array([5], np.int32)), ("status", np.array([BAD], np.int8))):
        with pytest.raises(KeyboardInterrupt):
            write_chunk(store.node(name).metadata, path / name, (1,), value)
    monkeypatch.undo()
    assert store.nonfinite()[1] == 3 and store.status()[1] == COMPLETE


@settings(max_examples=60, deadline=None)
@given(size=st.integers(0, 3 * FILL_BLOCK + 5), where=st.floats(0, 1), differs=st.booleans(),
       fill=st.sampled_from([0, -1, 7]))
def test_the_blockwise_fill_check_equals_the_whole_comparison(size: int, where: float, differs: bool,
                                                              fill: int) -> None:
    data = np.full(size, fill, np.int8)
    if differs and size:
        data[min(size - 1, int(where * size))] = fill + 1
    assert _all_fill(data.reshape(1, -1), fill) == bool(np.all(data == fill))


def test_a_store_made_at_another_zstd_level_is_written_at_its_own(tiny_train_store: Path, tmp_path: Path,
                                                                   monkeypatch) -> None:
    """The writes take the codecs from the array's metadata: a store made at zstd level 3 (as
    stores were before level 1) gets level-3 chunks when it is resumed."""
    from numcodecs import Zstd
    from zarr.codecs import ZstdCodec

    monkeypatch.setattr(store_module, "COMPRESSOR", ZstdCodec(level=3))
    path = tmp_path / "level3.zarr"
    store = new_store(tiny_train_store, path)
    monkeypatch.undo()
    shape = store.spec.grid.shape
    temporal = np.random.default_rng(1).integers(0, 4, shape).astype(np.uint8)
    store.write_sample(2, np.ones(shape, np.int8), temporal, 0, objects.SampleObjects(np.zeros((0, 5), np.float32),
                                                                                      np.zeros(0, np.int32)))
    chunk = path / "temporal" / store.node("temporal").metadata.encode_chunk_key((2, 0, 0, 0))
    assert chunk.read_bytes() == Zstd(level=3).encode(temporal)
    assert store.node("temporal").metadata.codecs[-1].level == 3
    np.testing.assert_array_equal(store.temporal_raw(2), temporal)
