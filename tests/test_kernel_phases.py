"""The phases of the full recompute and of the online pass, each on a small grid worked out by hand.

The grid: 4 x 2 x 2 voxels of 1 m, x in [0, 4), y in [-1, 1), z in [-1, 1); the voxel of (x, y, z)
is index floor(x) + 4 * (floor(y) + 1) + 8 * (floor(z) + 1). The sensor sits at (0.5, 0.5, 0.5),
in voxel 12 + 0 = 12 (x 0, y row 1, z layer 1), and its rays run along +x through voxels 12..15.
"""

from __future__ import annotations

import numpy as np
from wysiwyg.pipeline import online, raycast
from wysiwyg.pipeline.config import Grid
from wysiwyg.pipeline.online import OnlineScratch
from wysiwyg.pipeline.raycast import AugmentInputs, AugmentScratch
from wysiwyg.pipeline.store import HIT_STEP, MISS_STEP
from wysiwyg.pipeline.traversal import CULLING, DRILLING, NO_BLOCKER, SEVERAL_OBJECTS, kernel_grid

GRID = Grid(x_min=0.0, x_max=4.0, y_min=-1.0, y_max=1.0, z_min=-1.0, z_max=1.0, voxel=1.0)
KGRID = kernel_grid(GRID)
ORIGIN = np.array([[0.5, 0.5, 0.5]], np.float32)


def _voxel(x: float, y: float = 0.5, z: float = 0.5) -> int:
    return int(np.floor(x)) + 4 * (int(np.floor(y)) + 1) + 8 * (int(np.floor(z)) + 1)


def _inputs(real, pasted, objects, skip=None) -> AugmentInputs:
    real = np.asarray(real, np.float32).reshape(-1, 3)
    pasted = np.asarray(pasted, np.float32).reshape(-1, 3)
    skip = np.zeros(len(real), bool) if skip is None else np.asarray(skip, bool)
    return AugmentInputs(real, np.array([0, len(real)]), skip, pasted, np.array([0, len(pasted)]),
                         np.asarray(objects, np.int64), ORIGIN)


def _scratch(data: AugmentInputs):
    return AugmentScratch(GRID).kernel_scratch(len(data.points), len(data.pasted))


def test_pasted_endpoints_block_by_object_and_a_shared_voxel_blocks_all() -> None:
    # object 0 at x 2.2 and 2.8 (voxel 14), object 1 at x 2.5 (voxel 14 too) and x 3.5 (voxel 15)
    data = _inputs([], [[2.2, 0.5, 0.5], [2.8, 0.5, 0.5], [3.5, 0.5, 0.5], [2.5, 0.5, 0.5]], [0, 0, 1, 1])
    work = _scratch(data)
    raycast._block_pasted_endpoints(data, 0, KGRID, work.blocker_q, work.end_q)
    assert work.end_q[:4].tolist() == [14, 14, 15, 14]
    assert work.blocker_q[14] == SEVERAL_OBJECTS and work.blocker_q[15] == 1 + 1
    assert (np.delete(work.blocker_q, [14, 15]) == NO_BLOCKER).all()


def test_real_rays_are_sorted_and_a_point_a_pasted_ray_crossed_is_drilled() -> None:
    # a pasted ray crossed voxel 13 (its plane bit), a pasted endpoint lies in 15; real points end
    # in 13 (drilled), in 14 (kept, occupied) and in 15 (a pasted endpoint's voxel: not drilled)
    data = _inputs([[1.5, 0.5, 0.5], [2.5, 0.5, 0.5], [3.5, 0.5, 0.5]], [[3.6, 0.5, 0.5]], [0])
    work = _scratch(data)
    bit = np.uint16(1)
    work.plane[13] = bit
    raycast._block_pasted_endpoints(data, 0, KGRID, work.blocker_q, work.end_q)  # voxel 15: object 0
    keep = np.zeros(3, bool)
    n_plain, n_meet, n_drilled = raycast._sort_real_rays(data, 0, KGRID, DRILLING, 1, bit, False, work, keep)
    assert (n_plain, n_meet, n_drilled) == (3, 0, 1)
    assert keep.tolist() == [False, True, True]
    assert work.drilled_list[0] == 13 and work.drilled[13]
    assert work.occ[[13, 14, 15]].tolist() == [1, 1, 1]  # the drilled bit is cleared at the sweep's end
    raycast._settle_sweep(data, 0, bit, n_drilled, 0, work, keep, np.zeros(1, bool))
    assert work.occ[13] == 0 and not work.drilled[13] and work.occ[14] == 1
    assert work.blocker_q[15] == NO_BLOCKER  # cleared for the next sweep


def test_culling_stamps_real_endpoints_and_stops_pasted_rays_there() -> None:
    # a real point in voxel 14; the pasted point behind it (voxel 15) is culled, its ray free to 13
    data = _inputs([[2.5, 0.5, 0.5]], [[3.5, 0.5, 0.5]], [0])
    work = _scratch(data)
    bit = np.uint16(1)
    raycast._block_pasted_endpoints(data, 0, KGRID, work.blocker_q, work.end_q)
    keep_p, keep_q = np.zeros(1, bool), np.zeros(1, bool)
    raycast._sort_real_rays(data, 0, KGRID, CULLING, 7, bit, False, work, keep_p)
    assert work.p_stamp[14] == 7
    raycast._culled_pasted_rays(data, 0, KGRID, 7, bit, work, keep_q, np.empty(16, np.int64))
    assert not keep_q[0]
    assert np.flatnonzero(work.plane).tolist() == [12, 13] and work.occ[15] == 0


def test_the_pasted_rays_are_listed_by_object_and_lift_their_own_blockers() -> None:
    # object 1's point first in the sweep, object 0's second, object 1's third
    data = _inputs([], [[1.5, 0.5, 0.5], [3.5, 0.5, 0.5], [1.6, 0.5, 0.5]], [1, 0, 1])
    work = _scratch(data)
    raycast._block_pasted_endpoints(data, 0, KGRID, work.blocker_q, work.end_q)
    q_start = raycast._pasted_rays_by_object(data, 0, 2, work)
    assert q_start.tolist() == [0, 1, 3] and work.q_rays[:3].tolist() == [1, 0, 2]
    assert raycast._lift_own_blockers(data, 0, 1, q_start, work) == 1  # voxel 13, once for its two points
    assert work.blocker_q[13] == NO_BLOCKER and work.blocker_q[15] == 1 and work.own[0] == 13


def test_a_pasted_ray_stops_at_another_objects_voxel_and_drills_a_real_point() -> None:
    """One sweep of the kernel: object 0 ends in voxel 15, object 1 in 13, a real point in 14.
    Object 0's ray stops at 13 (not kept); object 1's is kept (13 occupied); the real point's ray
    crosses 13, a pasted voxel, and stops there: not kept, 14 unknown."""
    data = _inputs([[2.5, 0.5, 0.5]], [[3.5, 0.5, 0.5], [1.5, 0.5, 0.5]], [0, 1])
    scratch = AugmentScratch(GRID)
    work = scratch.kernel_scratch(1, 2)
    keep_p, keep_q = np.zeros(1, bool), np.zeros(2, bool)
    raycast._augmented_sweeps(data, KGRID, DRILLING, scratch.marks(1), work, keep_p, keep_q, 0, 1)
    assert keep_q.tolist() == [False, True] and keep_p.tolist() == [False]
    assert np.flatnonzero(work.occ).tolist() == [13]
    assert np.flatnonzero(work.plane).tolist() == [12]  # every ray frees the sensor's voxel only
    hits, misses = np.zeros(16, np.uint8), np.zeros(16, np.uint8)
    raycast._flush_planes(work.plane, work.occ, hits, misses)
    assert np.flatnonzero(hits).tolist() == [13] and np.flatnonzero(misses).tolist() == [12]
    assert not work.plane.any() and not work.occ.any() and not work.blocker_q.any()  # left cleared


def test_the_online_passs_endpoint_step_puts_the_pasted_voxels_in_u() -> None:
    scratch = OnlineScratch(GRID).arrays
    pasted = np.array([[2.5, 0.5, 0.5], [2.6, 0.5, 0.5], [3.5, -0.5, -0.5]], np.float32)
    end_q = np.empty(3, np.int64)
    n = online._pasted_endpoints(pasted, np.array([0, 0, 1]), KGRID, scratch, end_q)
    assert n == 2 and scratch.touched[:2].tolist() == [14, _voxel(3.5, -0.5, -0.5)] == [14, 3]
    assert end_q.tolist() == [14, 14, 3]
    assert scratch.flags[14] == online._IN_U | online._BLOCKS and scratch.blocker_q[3] == 2


def test_the_online_passs_last_step_moves_each_code_from_the_old_label_to_the_new() -> None:
    """Voxel 13: free before, occupied after (a pasted endpoint): a miss becomes a hit. Voxel 14:
    free before (a window ray) and unobserved after: the miss goes. Voxel 15: a real endpoint
    whose ray Alg. 1 stopped (its only one): the hit becomes a miss where a pasted ray crosses it."""
    hit, miss = raycast_steps = (HIT_STEP, MISS_STEP)
    scratch = OnlineScratch(GRID).arrays
    codes = np.zeros(16, np.uint8)
    codes[[13, 14, 15]] = [2 * miss, miss, hit + miss]
    scratch.touched[:3] = [13, 14, 15]
    scratch.flags[13] = online._IN_U | online._OLD_FREE | online._PASTED_END
    scratch.flags[14] = online._IN_U | online._OLD_FREE
    scratch.flags[15] = online._IN_U | online._NEW_FREE
    scratch.ends[15] = 1 + online._LOST_END
    online._apply_changes(codes, 2, 5, *raycast_steps, scratch, 3)
    assert codes[[13, 14, 15]].tolist() == [hit + miss, 0, 2 * miss]
    assert (scratch.flags == 0).all()  # cleared as read
