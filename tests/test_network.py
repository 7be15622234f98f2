"""Shapes through the detector for every fusion mode, pillarization by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_batch import pillarize_reference
from wysiwyg.model.anchors import LARGE_HEAD, SMALL_HEAD, anchor_grid, head_anchors
from wysiwyg.model.network import TwoStreamPointPillars, scatter
from wysiwyg.model.pillars import pillarize
from wysiwyg.pipeline.config import Fusion, load_config

TINY = load_config("tiny")


def test_pillarize_by_hand() -> None:
    grid = TINY.grid
    pts = np.array([[0, 0.1, 0.2, -1.0, 0.0], [0, 0.3, 0.4, -1.2, 0.05], [1, -10.2, 5.1, 0.0, 0.1],
                    [0, 99.0, 0.0, 0.0, 0.0]], np.float32)  # the last is outside the grid
    p = pillarize(pts, grid, max_points=4, max_pillars=10)
    assert p.features.shape == (2, 4, 8) and p.mask.sum() == 3
    coords = {tuple(c) for c in p.coords.tolist()}
    assert coords == {(0, 64, 64), (1, 74, 43)}
    row = [i for i, c in enumerate(p.coords.tolist()) if c[0] == 0][0]
    feats = p.features[row][p.mask[row]]
    mean = np.array([0.2, 0.3, -1.1])
    got = sorted(feats.tolist())
    want = sorted([[np.hypot(0.1, 0.2), -1.0, 0.0, *(np.array([0.1, 0.2, -1.0]) - mean), 0.1 - 0.25, 0.2 - 0.25],
                   [np.hypot(0.3, 0.4), -1.2, 0.05, *(np.array([0.3, 0.4, -1.2]) - mean), 0.3 - 0.25, 0.4 - 0.25]])
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_pillar_limits_are_kept() -> None:
    rng = np.random.default_rng(1)
    pts = np.concatenate([np.zeros((500, 1)), rng.uniform(-1, 1, (500, 2)), rng.uniform(-2, 0, (500, 1)),
                          np.zeros((500, 1))], 1).astype(np.float32)
    p = pillarize(pts, TINY.grid, max_points=5, max_pillars=3)
    assert p.features.shape == (3, 5, 8) and p.mask.all()


def test_pillars_are_filled_in_point_order() -> None:
    """As the release's voxel generator: an overflowing pillar keeps its first points (the
    keyframe's, which come first), a sample its first pillars."""
    grid = TINY.grid  # 0.5 m cells
    keyframe = np.array([[0, 0.1, 0.1, -1.0, 0.0]] * 3, np.float32)
    older = np.array([[0, 0.2, 0.2, -1.0, 0.3]] * 4, np.float32)
    pasted = np.array([[0, 0.3, 0.3, -1.0, 0.1]] * 2, np.float32)
    elsewhere = np.array([[0, 5.1, 5.1, -1.0, 0.0], [0, -5.1, 5.1, -1.0, 0.0], [1, 7.1, 7.1, -1.0, 0.0]], np.float32)
    pts = np.concatenate([keyframe, elsewhere[:1], older, pasted, elsewhere[1:]])
    p = pillarize(pts, grid, max_points=4, max_pillars=2)
    dt = p.features[..., 2]  # the time lag of each kept point
    first = p.coords.tolist().index([0, 64, 64])
    assert dt[first][p.mask[first]].tolist() == pytest.approx([0.0, 0.0, 0.0, 0.3])  # the keyframe, then one more
    # sample 0 keeps its first two pillars (the shared one and the one at (5.1, 5.1)), sample 1 its only one
    assert p.coords.tolist() == [[0, 64, 64], [0, 74, 74], [1, 78, 78]]


def test_scatter_places_pillars() -> None:
    feats = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    coords = torch.tensor([[0, 1, 2], [1, 0, 0]])
    img = scatter(feats, coords, 2, (2, 3))
    assert img.shape == (2, 2, 2, 3)
    assert img[0, :, 1, 2].tolist() == [1.0, 2.0] and img[1, :, 0, 0].tolist() == [3.0, 4.0]
    assert img.sum() == 10.0


@pytest.mark.parametrize("fusion", [f.value for f in Fusion])
def test_shapes_for_every_fusion_mode(fusion: str) -> None:
    from dataclasses import replace

    cfg = replace(TINY.detector, fusion=fusion)
    net = TwoStreamPointPillars(TINY.grid, cfg).eval()
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.integers(0, 2, (2000, 1)), rng.uniform(-30, 30, (2000, 2)),
                          rng.uniform(-3, 1, (2000, 1)), rng.uniform(0, 0.5, (2000, 1))], 1).astype(np.float32)
    pillars = pillarize(pts, TINY.grid, cfg.max_points_per_pillar, cfg.max_pillars_train)
    vis = torch.rand(2, *TINY.grid.shape)
    with torch.no_grad():
        out = net(pillars, vis, batch_size=2)
    nz, ny, nx = TINY.grid.shape
    grid = TINY.grid
    # large head: the backbone's common map, 1/4 of the pillar grid; small head: block 1, cropped
    large_anchors, _ = anchor_grid(LARGE_HEAD, (grid.x_min, grid.x_max), (grid.y_min, grid.y_max), (ny // 4, nx // 4))
    assert out.large.cls.shape == (2, large_anchors.shape[0], 1)  # tiny: one logit, the anchor's own class
    assert out.large.box.shape == (2, large_anchors.shape[0], 9) and out.large.dir.shape[-1] == 2
    rows, cols = net.small_crop()
    h, w = rows.stop - rows.start, cols.stop - cols.start
    small_anchors, _ = anchor_grid(SMALL_HEAD, (0, 1), (0, 1), (h, w))
    assert out.small.cls.shape == (2, small_anchors.shape[0], 1)
    anchors = head_anchors(TINY.grid, cfg)
    assert anchors.large.shape[0] == out.large.cls.shape[1] and anchors.small.shape[0] == out.small.cls.shape[1]
    if fusion == "none":
        assert net.backbone.out_channels == sum(f * 2 // 3 for f in cfg.upsample_filters)  # vanilla widths


def test_paper_config_widths() -> None:
    cfg = load_config("paper")
    net = TwoStreamPointPillars(cfg.grid, cfg.detector)
    assert net.backbone.out_channels == 576 and net.backbone.blocks[0][0][0].in_channels == 64 + 32
    vanilla = TwoStreamPointPillars(cfg.grid, __import__("dataclasses").replace(cfg.detector, fusion="none"))
    assert vanilla.backbone.out_channels == 384 and vanilla.backbone.blocks[0][0][0].in_channels == 64
    rows, cols = net.small_crop()
    assert (rows.stop - rows.start, cols.stop - cols.start) == (160, 160)


def test_a_vanilla_as_wide_as_the_two_stream_network() -> None:
    """The width control: vanilla PointPillars at full width has the two-stream network's
    parameter count within 10 %; at the paper's two thirds it has about half."""
    from dataclasses import replace

    def count(grid, det):
        return sum(p.numel() for p in TwoStreamPointPillars(grid, det).parameters())

    for cfg in (TINY, load_config("paper")):
        two_stream = count(cfg.grid, cfg.detector)
        assert abs(count(cfg.grid, replace(cfg.detector, fusion="none", vanilla_width=1.0)) / two_stream - 1) < 0.1
        assert count(cfg.grid, replace(cfg.detector, fusion="none")) < 0.6 * two_stream


def _random_points(rng: np.random.Generator, n: int, samples: int, spread: float) -> np.ndarray:
    """Points in few cells (so that pillars overflow) and some outside the grid; batch column sorted."""
    batch = np.sort(rng.integers(0, samples, n))
    xy = rng.normal(0.0, spread, (n, 2))
    xy[rng.random(n) < 0.05] = 200.0  # outside the grid
    z = rng.uniform(-6.0, 4.0, n)  # some above or below it
    return np.concatenate([batch[:, None], xy, z[:, None], rng.uniform(0, 0.5, (n, 1))], 1).astype(np.float32)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(0, 400), samples=st.integers(1, 3),
       spread=st.sampled_from([0.3, 2.0, 20.0]), max_points=st.integers(1, 6), max_pillars=st.integers(1, 40))
def test_pillarize_equals_the_reference(seed: int, n: int, samples: int, spread: float, max_points: int,
                                        max_pillars: int) -> None:
    pts = _random_points(np.random.default_rng(seed), n, samples, spread)
    if n == 0:
        pts = np.zeros((0, 5), np.float32)
    got = pillarize(pts, TINY.grid, max_points, max_pillars)
    want = pillarize_reference(pts, TINY.grid, max_points, max_pillars)
    for field in ("features", "mask", "coords"):
        assert torch.equal(getattr(got, field), getattr(want, field)), field


def test_pillarize_equals_the_reference_on_the_real_sweep(real_sweep_path) -> None:
    from wysiwyg.pipeline.sweeps import load_sweep

    cfg = load_config("paper")
    sweep = load_sweep(real_sweep_path)
    # two samples: the sweep, and the sweep shifted by 0.1 m, each with a time column
    pts = np.concatenate([np.concatenate([np.full((len(sweep), 1), b, np.float32), sweep[:, :3] + 0.1 * b,
                                          np.full((len(sweep), 1), 0.05 * b, np.float32)], 1) for b in (0, 1)])
    det = cfg.detector
    got = pillarize(pts, cfg.grid, det.max_points_per_pillar, det.max_pillars_train)
    want = pillarize_reference(pts, cfg.grid, det.max_points_per_pillar, det.max_pillars_train)
    assert got.features.shape[0] > 1000
    for field in ("features", "mask", "coords"):
        assert torch.equal(getattr(got, field), getattr(want, field)), field


class _PillarsOf(torch.utils.data.Dataset):
    """Pillars of fixed random points, and their zeroed padding's footprint, made where it runs."""

    def __init__(self, points: list[np.ndarray]) -> None:
        self.points = points

    def __len__(self) -> int:
        return len(self.points)

    def __getitem__(self, i: int):
        p = pillarize(self.points[i], TINY.grid, max_points=6, max_pillars=50)
        return p.features, p.mask, p.coords, p.features.is_shared()


def test_pillars_made_in_a_dataloader_worker_are_shared_and_equal_those_made_here() -> None:
    rng = np.random.default_rng(3)
    points = [_random_points(rng, 300, 2, 2.0) for _ in range(6)]
    here = [_PillarsOf(points)[i] for i in range(len(points))]
    loader = torch.utils.data.DataLoader(_PillarsOf(points), batch_size=None, num_workers=1)
    for (feats, mask, coords, shared), (f0, m0, c0, shared0) in zip(loader, here, strict=True):
        assert shared and not shared0  # made in shared memory by the worker: sent without a copy
        assert torch.equal(feats, f0) and torch.equal(mask, m0) and torch.equal(coords, c0)

