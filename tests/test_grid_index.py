"""One index rule: the kernels, the pillars and inspection put a point on a voxel face in the same voxel."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from wysiwyg.model.pillars import pillarize
from wysiwyg.pipeline import raycast
from wysiwyg.pipeline.config import load_config
from wysiwyg.pipeline.inspection import slice_index

GRIDS = {name: load_config(name).grid for name in ("paper", "tiny")}


def face_points(grid, keys: np.ndarray, nudges: np.ndarray) -> np.ndarray:
    """Points on voxel faces (key * voxel), or one float32 step below or above them."""
    faces = (keys * grid.voxel).astype(np.float32)
    below, above = np.nextafter(faces, np.float32(-np.inf)), np.nextafter(faces, np.float32(np.inf))
    return np.where(nudges < 0, below, np.where(nudges > 0, above, faces)).astype(np.float32)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(sorted(GRIDS)), st.integers(0, 2**32 - 1))
def test_points_on_faces_fall_in_the_same_voxel_everywhere(name: str, seed: int) -> None:
    grid = GRIDS[name]
    rng = np.random.default_rng(seed)
    n = 200
    lo, dims = grid.lower_key, grid.dims_xyz
    keys = rng.integers(lo - 1, lo + dims + 1, size=(n, 3))  # a voxel beyond each face of the grid too
    pts = face_points(grid, keys, rng.integers(-1, 2, size=(n, 3)))
    index = grid.voxel_index(pts)
    inside = np.all((index >= 0) & (index < dims), axis=1)
    # the kernels: the voxels holding endpoints are the occupied ones (occupied wins over free)
    volume = raycast.instantaneous_visibility(pts, np.array([0.1, 0.1, 0.1]), grid)
    occupied = {tuple(v) for v in np.argwhere(volume == 1)}  # (z, y, x)
    assert occupied == {(z, y, x) for x, y, z in index[inside]}
    # the pillars: the same x, y cells, and the points outside the grid dropped
    batch = np.concatenate([np.zeros((n, 1), np.float32), pts, np.zeros((n, 1), np.float32)], 1)
    pillars = pillarize(batch, grid, max_points=n, max_pillars=n)
    assert {tuple(c) for c in pillars.coords[:, 1:].tolist()} == {(y, x) for x, y, _ in index[inside]}
    assert int(pillars.mask.sum()) == int(inside.sum())
    # inspection's slice of a height on a face
    for (_, _, z), (_, _, iz), ok in zip(pts, index, inside, strict=True):
        if ok:
            assert slice_index(grid, float(z)) == iz
