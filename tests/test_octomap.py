"""Cross-check with OctoMap itself (pyoctomap) on the real nuScenes sweep in ../shared.

OctoMap's octree prunes eight equal children into their parent; the readout expands every leaf
back into the 0.25 m voxels it covers, inside the grid.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import required_module
from wysiwyg.pipeline import raycast
from wysiwyg.pipeline.config import LogOddsConfig, load_config
from wysiwyg.pipeline.sweeps import drop_near_sensor, load_sweep, moved_copies

pyoctomap = required_module("pyoctomap")
GRID = load_config("paper").grid
SEQUENCE = 11


def octomap_volume(sweeps, origins, cfg: LogOddsConfig) -> np.ndarray:
    """Log-odds per voxel of the grid from OctoMap's insertPointCloud (NaN: unknown)."""
    tree = pyoctomap.OcTree(GRID.voxel)
    tree.setProbHit(1 / (1 + np.exp(-cfg.hit)))
    tree.setProbMiss(1 / (1 + np.exp(-cfg.miss)))
    if cfg.clamp:
        tree.setClampingThresMin(1 / (1 + np.exp(-cfg.clamp_min)))
        tree.setClampingThresMax(1 / (1 + np.exp(-cfg.clamp_max)))
    else:  # wide enough never to bind over these sweeps
        tree.setClampingThresMin(1e-7)
        tree.setClampingThresMax(1 - 1e-7)
    for pts, origin in zip(sweeps, origins, strict=True):
        tree.insertPointCloud(np.ascontiguousarray(pts[:, :3], dtype=np.float64), np.asarray(origin, np.float64))
    values = np.full(GRID.shape, np.nan, dtype=np.float32)
    lo = GRID.lower_key
    for leaf in tree.begin_leafs_bbx(GRID.lower + 1e-6, GRID.lower + GRID.voxel * GRID.dims_xyz - 1e-6):
        centre, size = np.array(leaf.getCoordinate()), leaf.getSize()
        x0, y0, z0 = np.round((centre - size / 2) / GRID.voxel).astype(int) - lo
        m = int(round(size / GRID.voxel))
        node = tree.search(centre)
        values[max(z0, 0):z0 + m, max(y0, 0):y0 + m, max(x0, 0):x0 + m] = node.getLogOdds()
    return values


@pytest.fixture(scope="module")
def real_points(real_sweep_path) -> np.ndarray:
    return drop_near_sensor(load_sweep(real_sweep_path), 1.0)


def test_one_sweep_equals_octomap_voxel_for_voxel(real_points) -> None:
    ours = raycast.instantaneous_visibility(real_points, np.zeros(3), GRID)
    theirs = octomap_volume([real_points], np.zeros((1, 3)), LogOddsConfig())
    labels = np.where(np.isnan(theirs), 0, np.where(theirs > 0, 1, -1)).astype(np.int8)
    assert np.count_nonzero(ours) > 400_000
    np.testing.assert_array_equal(ours, labels)


@pytest.mark.parametrize("clamp", [False, True], ids=["unclamped", "clamped"])
def test_eleven_sweeps_equal_octomap_logodds(real_points, clamp: bool) -> None:
    sweeps, origins = moved_copies(real_points, SEQUENCE)
    cfg = LogOddsConfig(clamp=clamp)
    ours, known = raycast.temporal_logodds(sweeps, origins, GRID, cfg)
    theirs = octomap_volume(sweeps, origins, cfg)
    np.testing.assert_array_equal(known, ~np.isnan(theirs))
    # unclamped: our sum is hits * hit + misses * miss, OctoMap adds float32 updates one by one,
    # so the two may differ in the last bits; clamped: the same order and arithmetic, exactly
    atol = 0.0 if clamp else 2e-6
    equal = np.abs(ours[known] - theirs[known]) <= atol
    assert equal.all(), f"{(~equal).sum()} of {known.sum()} known voxels differ"
