"""The paper config trains as the authors' release does: targets, pasting, schedule (docs/recipe.md's
recipe table)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from wysiwyg.model.anchors import ANCHORS, IGNORE, NEGATIVE, assign
from wysiwyg.model.augment import paste, pasted_by_sweep, sample_objects
from wysiwyg.model.boxes import bev_overlaps
from wysiwyg.model.dataset import Collate, StoreDataset
from wysiwyg.model.network import TwoStreamPointPillars
from wysiwyg.pipeline.classes import DETECTION_CLASSES
from wysiwyg.pipeline.config import load_config
from wysiwyg.pipeline.objects import open_objects
from wysiwyg.pipeline.store import VisibilityStore
from wysiwyg.pipeline.sweeps import DT, NETWORK_COLUMNS

PAPER = load_config("paper")
TINY = load_config("tiny")
# the paper's recipe at the tiny grid (the paper grid is too slow for a test)
RECIPE = dataclasses.replace(TINY, detector=dataclasses.replace(TINY.detector, class_logits="all",
                                                               regress_velocity=False, nms="class_agnostic"),
                             augment=dataclasses.replace(PAPER.augment, max_per_class=4, flip_x=False,
                                                         flip_y=False),
                             train=dataclasses.replace(TINY.train, keep_partial_batch=True, range_filter_pasted=True))


def test_the_paper_config_is_the_releases() -> None:
    d, a, t = PAPER.detector, PAPER.augment, PAPER.train
    assert (d.class_logits, d.regress_velocity, d.nms, d.nms_iou, d.nms_pre_max, d.nms_post_max) == \
        ("all", False, "class_agnostic", 0.5, 1000, 300)
    assert (d.nms_box, d.post_center_range) == ("enclosing", (-59.6, -59.6, -10.0, 59.6, 59.6, 10.0))
    assert (a.classes, a.max_per_class, a.min_points, a.pasted_weight) == (("bus", "trailer", "truck"), 4, 0, 0.5)
    assert a.scene_boxes == "with_points"
    assert (t.steps, t.epochs, t.batch_size, t.frame_stride, t.min_target_points) == (0, 20, 3, 1, 1)
    assert t.keep_partial_batch and t.range_filter_pasted
    assert (d.max_points_per_pillar, d.max_pillars_train, d.max_pillars_eval) == (60, 25000, 30000)
    net = TwoStreamPointPillars(PAPER.grid, d)
    per_cell = net.large_head.anchors
    assert net.large_head.cls.out_channels == per_cell * 10 and net.large_head.box.out_channels == per_cell * 7


def test_training_targets_are_boxes_with_points_inside_the_range(tiny_train_store: Path) -> None:
    store = VisibilityStore.open(tiny_train_store)
    train = StoreDataset(tiny_train_store, RECIPE, train=True, augment_mode="none")
    evaluation = StoreDataset(tiny_train_store, RECIPE, train=False)
    dropped = 0
    for k in range(0, len(train), 5):
        i = int(train.samples[k])
        b = store.index.boxes(i)
        item = train[k]
        wanted = (b.num_points > 0) & (np.abs(b.box[:, 0]) < 32) & (np.abs(b.box[:, 1]) < 32)
        np.testing.assert_array_equal(item.boxes[:, :7], b.box[wanted])
        dropped += int((~wanted).sum())
        j = int(np.flatnonzero(evaluation.samples == i)[0])
        assert len(evaluation[j].boxes) == len(b)  # evaluation keeps every box (the devkit filters)
    assert dropped > 0


def test_the_paper_schedule_is_the_releases_length() -> None:
    """The release: ceil(28,130 / 3) x 20 = 187,540 steps on every train frame of nuScenes."""
    from wysiwyg.model.train import steps_per_epoch

    t = PAPER.train
    assert steps_per_epoch(28130, t.batch_size, t.keep_partial_batch) * t.epochs == 187540
    assert steps_per_epoch(28130, 3, False) * 20 == 187520  # dropping the partial batch loses 20 steps
    assert steps_per_epoch(321, 3, True) == 107 and steps_per_epoch(322, 3, True) == 108


def test_every_frame_in_every_epoch(tiny_train_store: Path) -> None:
    """With the partial batch kept, each epoch's batches hold every frame once, in an order that
    differs between epochs and repeats for the same (seed, epoch)."""
    from wysiwyg.model.train import epoch_loader

    train = StoreDataset(tiny_train_store, RECIPE, train=True, augment_mode="none", limit=7)
    assert len(train) == 7 and RECIPE.train.frame_stride == 1
    store = VisibilityStore.open(tiny_train_store)
    assert len(StoreDataset(tiny_train_store, RECIPE, train=True, augment_mode="none")) == len(store)
    orders = []
    for epoch in range(2):
        train.set_epoch(epoch)
        loader = epoch_loader(train, lambda items: [it.token for it in items], 3, epoch, 0, 0, True)
        batches = list(loader)
        assert [len(b) for b in batches] == [3, 3, 1]
        tokens = [t for b in batches for t in b]
        assert sorted(tokens) == sorted(str(store.index.token[i]) for i in train.samples)
        orders.append(tokens)
    assert orders[0] != orders[1]
    again = [t for b in epoch_loader(train, lambda items: [it.token for it in items], 3, 1, 0, 0, True) for t in b]
    assert again == orders[1]
    dropped = list(epoch_loader(train, lambda items: [it.token for it in items], 3, 0, 0, 0, False))
    assert [len(b) for b in dropped] == [3, 3]


def test_pasted_boxes_outside_the_range_are_no_targets(tiny_train_store: Path) -> None:
    """The release range-filters every box after pasting: a pasted box centred outside the grid is no
    target (range_filter_pasted); without it, the pasted boxes all stay."""
    far = dataclasses.replace(RECIPE, augment=dataclasses.replace(RECIPE.augment, mode="naive",
                                                                   classes=DETECTION_CLASSES, max_per_class=6))
    ds = StoreDataset(tiny_train_store, far, train=True)
    outside = np.abs(ds.db.box(np.arange(len(ds.db.label)))[:, :2]).max(axis=1) >= 32
    assert outside.any()  # the database holds objects of the whole sweep, beyond the grid
    keep_all = StoreDataset(tiny_train_store, dataclasses.replace(far, train=dataclasses.replace(
        far.train, range_filter_pasted=False)), train=True)
    dropped = 0
    for k in range(0, len(ds), 3):
        filtered, kept = ds[k], keep_all[k]
        assert filtered.pasted == kept.pasted
        assert (np.abs(filtered.boxes[:, :2]) < 32).all()
        n_own = int((kept.weights == 1).sum())
        pasted = kept.boxes[n_own:]
        assert len(pasted) == kept.pasted
        dropped += int((np.abs(pasted[:, :2]) >= 32).any(axis=1).sum())
        np.testing.assert_array_equal(filtered.boxes, kept.boxes[np.abs(kept.boxes[:, :2]).max(axis=1) < 32])
    assert dropped > 0


def test_pasting_counts_and_collides_with_every_box_with_points(tiny_train_store: Path) -> None:
    """scene_boxes "with_points" (the release): the boxes with points at any range count as already
    in the scene and are collision-tested; "targets": only those centred in the grid."""
    for scene_boxes in ("with_points", "targets"):
        cfg = dataclasses.replace(RECIPE, augment=dataclasses.replace(RECIPE.augment, mode="naive",
                                                                       scene_boxes=scene_boxes))
        ds = StoreDataset(tiny_train_store, cfg, train=True)
        store = VisibilityStore.open(tiny_train_store)
        outside_seen = False
        for k in range(0, len(ds), 4):
            i = int(ds.samples[k])
            b = store.index.boxes(i)
            with_points = b.num_points > 0
            present = with_points & ((np.abs(b.box[:, :2]).max(axis=1) < 32) if scene_boxes == "targets" else True)
            outside_seen |= bool((with_points & (np.abs(b.box[:, :2]).max(axis=1) >= 32)).any())
            rng = np.random.default_rng([ds.seed, ds.epoch, i])
            want = sample_objects(ds.db, b.box[present], b.label[present], cfg.augment, rng)
            assert ds[k].pasted == len(want)
            assert not bev_overlaps(ds.db.box(want).reshape(-1, 7), b.box[present]).any()
        assert outside_seen


def _reference_sampling(db, boxes, labels, cfg, rng):
    """The release's sampler written out: per class, max minus existing, one draw, collisions dropped."""
    chosen, taken = [], boxes[:, :7]
    for name in cfg.classes:
        c = DETECTION_CLASSES.index(name)
        pool = np.flatnonzero((db.label == c) & (db.num_points >= cfg.min_points))
        want = cfg.max_per_class - int((labels == c).sum())
        if want <= 0 or not len(pool):
            continue
        for k in rng.choice(pool, size=min(want, len(pool)), replace=False):
            if not bev_overlaps(db.box(int(k))[None], taken).any():
                chosen.append(int(k))
                taken = np.concatenate([taken, db.box(int(k))[None]])
    return chosen


def test_pasting_tops_each_class_up_to_four_in_one_draw(tiny_train_store: Path) -> None:
    store = VisibilityStore.open(tiny_train_store)
    db = open_objects(store.group, store.index, np.arange(len(store)), store.path, "x")
    cfg = RECIPE.augment
    ds = StoreDataset(tiny_train_store, RECIPE, train=True, augment_mode="none")
    pasted = collided = 0
    for k in range(len(ds)):
        scene = ds.scene(int(ds.samples[k]))
        for seed in range(3):
            chosen = sample_objects(db, scene.boxes, scene.labels, cfg, np.random.default_rng(seed))
            assert chosen.tolist() == _reference_sampling(db, scene.boxes, scene.labels, cfg,
                                                          np.random.default_rng(seed))
            for name in cfg.classes:
                c = DETECTION_CLASSES.index(name)
                existing = int((scene.labels == c).sum())
                assert existing + int((db.label[chosen] == c).sum()) <= max(existing, cfg.max_per_class)
            boxes = db.box(chosen).reshape(-1, 7)
            assert not bev_overlaps(boxes, scene.boxes[:, :7]).any()
            overlap = bev_overlaps(boxes, boxes)
            assert not (overlap & ~np.eye(len(boxes), dtype=bool)).any()
            pasted += len(chosen)
            drawn = sum(max(0, cfg.max_per_class - int((scene.labels == DETECTION_CLASSES.index(n)).sum()))
                        for n in cfg.classes)
            collided += drawn - len(chosen)
    assert pasted > 50 and collided > 0  # some draws collide and are not retried


def test_pasted_objects_weigh_half_in_the_targets(tiny_train_store: Path) -> None:
    ds = StoreDataset(tiny_train_store, RECIPE, train=True, augment_mode="naive", limit=4)
    from wysiwyg.model.anchors import head_anchors

    item = next(it for it in (ds[k] for k in range(len(ds))) if (it.weights < 1).any())
    n_scene = int((item.weights == 1).sum())
    assert (item.weights[n_scene:] == 0.5).all() and (item.weights[:n_scene] == 1).all()
    batch = Collate(RECIPE, head_anchors(RECIPE.grid, RECIPE.detector), train=True)([item])
    w = batch.large.weight[0][batch.large.labels[0] > 0]
    assert (w == 0.5).any() and (w == 1).any() and set(w.unique().tolist()) <= {0.5, 1.0}
    assert (batch.large.weight[0][batch.large.labels[0] <= 0] == 1).all()


def test_pasted_points_come_last(tiny_train_store: Path) -> None:
    """Points in the release's order, so that pillars keep the keyframe first: the scene's kept
    points sweep by sweep (keyframe first), then the pasted points that survive."""
    ds = StoreDataset(tiny_train_store, RECIPE, train=True, augment_mode="drilling", limit=6)
    for k in range(len(ds)):
        i = int(ds.samples[k])
        scene = ds.scene(i)
        chosen = sample_objects(ds.db, scene.boxes, scene.labels, RECIPE.augment, np.random.default_rng(k))
        if not len(chosen):
            continue
        out = paste(scene, ds.db, chosen, RECIPE.grid, "drilling", weight=0.5)
        points = out.scene.network_points()
        n_own = sum(int(kp.sum()) for kp in out.keep_points)
        assert 0 < n_own < len(points)
        own = np.concatenate([p[kp] for p, kp in zip(scene.sample.points, out.keep_points, strict=True)])
        np.testing.assert_array_equal(points[:n_own], own[:, NETWORK_COLUMNS].astype(np.float32))
        assert (np.diff(points[:n_own, 3]) >= 0).all()  # keyframe (dt 0) first, older sweeps after
        assert len(points) - n_own == sum(int(kq.sum()) for kq in out.keep_pasted)
        with pytest.raises(ValueError, match="already filtered"):  # its sample is the scene as read
            paste(out.scene, ds.db, chosen, RECIPE.grid, "drilling")
        return
    pytest.fail("nothing was pasted in six samples")


@pytest.mark.parametrize(("distance", "label"), [(0.6, "positive"), (0.7, "positive"), (0.75, "ignored"),
                                                 (0.8, "ignored"), (0.85, "negative")])
def test_cones_match_by_one_minus_squared_distance(distance: float, label: str) -> None:
    spec = ANCHORS["traffic_cone"]
    assert spec.by_distance and (spec.match, spec.unmatch) == (0.5, 0.35)
    cone = torch.tensor([[0.0, 0.0, -1.28, 0.4, 0.4, 1.06, 0.0, 0.0, 0.0]])
    anchors = torch.tensor([[0.3, 0.0, -1.28, 0.4, 0.4, 1.06, 0.0],  # the best anchor (always positive)
                            [distance, 0.0, -1.28, 0.4, 0.4, 1.06, 0.0]])
    t = assign(anchors, torch.zeros(2, dtype=torch.long), ("traffic_cone",), cone, torch.zeros(1, dtype=torch.long))
    want = {"positive": 1, "ignored": IGNORE, "negative": NEGATIVE}[label]
    assert int(t.labels[1]) == want and int(t.labels[0]) == 1
    assert math.isclose(1 - distance**2 >= 0.5, label == "positive")


def test_the_log_counts_the_objects_pasted(tiny_train_store: Path, tmp_path: Path) -> None:
    import json

    from wysiwyg.model.train import TrainOptions, train

    small = dataclasses.replace(RECIPE, detector=dataclasses.replace(RECIPE.detector, layer_nums=(1, 1, 1)))
    for mode, some in (("naive", True), ("none", False)):
        cfg = dataclasses.replace(small, augment=dataclasses.replace(small.augment, mode=mode))
        logs = train(cfg, TrainOptions(tiny_train_store, tmp_path / mode, epochs=1, batch_size=2, limit=6,
                                       max_steps=2))
        lines = [json.loads(x) for x in (tmp_path / mode / "metrics.jsonl").read_text().splitlines()]
        assert [x["pasted"] for x in lines] == [s.pasted for s in logs]
        assert (sum(s.pasted for s in logs) > 0) == some


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0, 0.6, allow_nan=False), min_size=1, max_size=11, unique=True),
       st.lists(st.lists(st.one_of(st.floats(-0.1, 0.7, allow_nan=False), st.sampled_from([0.0, 0.05, 0.1, 0.25])),
                         max_size=20), max_size=5))
def test_pasted_points_go_to_the_sweep_of_the_nearest_dt(dts, objects) -> None:
    """Pasted points go to the sweep of the nearest dt, the earlier one on a tie, each sweep's in
    the objects' order, with their object numbers (an object may have no points)."""
    dts = np.sort(np.asarray(dts))
    q_points = []
    for j, dt in enumerate(objects):
        q = np.zeros((len(dt), 5), np.float32)
        q[:, :3], q[:, 3], q[:, DT] = j, np.arange(len(dt)), dt  # (which row of which object, as the intensity)
        q_points.append(q)
    rows = [(j, row) for j, q in enumerate(q_points) for row in q]
    nearest = [int(np.abs(np.float64(row[DT]) - dts).argmin()) for _, row in rows]
    pasted, owners = pasted_by_sweep(q_points, dts)
    assert len(pasted) == len(owners) == len(dts)
    for s in range(len(dts)):
        mine = [(j, row) for (j, row), n in zip(rows, nearest, strict=True) if n == s]
        np.testing.assert_array_equal(pasted[s], np.array([row for _, row in mine], np.float32).reshape(-1, 5))
        np.testing.assert_array_equal(owners[s], [j for j, _ in mine])
        assert pasted[s].dtype == np.float32 and pasted[s].flags.c_contiguous


@settings(max_examples=60, deadline=None)
@given(st.tuples(st.integers(1, 4), st.integers(1, 6), st.integers(1, 7)),
       st.sampled_from(["uint8", "int8", "float32"]), st.sampled_from("xy"), st.booleans(), st.integers(0, 2**32 - 1))
def test_a_mirrored_volume_is_numpys_flip(shape, dtype, axis, strided, seed) -> None:
    """The volume of a flip is np.flip along x (the last axis) or y, of any dtype and layout."""
    from wysiwyg.model.augment import mirrored

    volume = np.random.default_rng(seed).integers(-100, 100, shape).astype(dtype)
    if strided:
        volume = np.asfortranarray(volume)
    out = mirrored(volume, axis)
    assert out.flags.c_contiguous and out.dtype == volume.dtype
    np.testing.assert_array_equal(out, np.flip(volume, axis=2 if axis == "x" else 1))
