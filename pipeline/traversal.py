"""The ray traversal core shared by the raycasting kernels and the online pass.

Every ray is walked with Amanatides & Woo (1987) exactly as OctoMap's ``computeRayKeys`` does
it (float32 inputs and direction, double-precision tMax/tDelta accumulated step by step, ties
between axes broken towards the later axis, the same two stopping rules), so the voxels a ray
crosses equal OctoMap's voxel for voxel. A point's voxel is OctoMap's key, floor(coordinate *
(1 / voxel)) on the float32 coordinate less the grid's lower key: the rule of
:meth:`~wysiwyg.pipeline.config.Grid.voxel_index`.

Everything here is a numba function the kernels inline or call, or a validating wrapper helper;
nothing holds state.
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import NamedTuple

import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic, overload
from wysiwyg.pipeline import lanes
from wysiwyg.pipeline.config import Grid
from wysiwyg.pipeline.jit import JIT, ngjit
from wysiwyg.pipeline.lanes import LANES

OCCUPIED = np.int8(1)
UNKNOWN = np.int8(0)
FREE = np.int8(-1)

NO_VOXEL = -1  # the end voxel of a point outside the grid


class Mode(IntEnum):
    """Alg. 1's treatment of the rays of pasted points (paper Sec. 3.2); the kernels take the value."""

    NAIVE = 0  # no interaction with the scene's voxels
    CULLING = 1  # stopped by voxels holding original points
    DRILLING = 2  # pass through them and set them free

    @classmethod
    def parse(cls, name: str) -> Mode:
        try:
            return cls[name.upper()]
        except KeyError:
            raise ValueError(f"mode must be one of {[m.name.lower() for m in cls]}, got {name!r}") from None


MODES = tuple(m.name.lower() for m in Mode)
CULLING, DRILLING = int(Mode.CULLING), int(Mode.DRILLING)  # the values the kernels compare

# A voxel's code in the pasted endpoints' table (blocker_q, int16): which object's endpoints it holds
NO_BLOCKER = 0  # none; otherwise object + 1
SEVERAL_OBJECTS = -1  # endpoints of more than one object: it blocks every object's rays


@nb.njit(**JIT, inline="always")
def mark_blocker(blocker_q, v, obj):
    """Records in blocker_q that voxel v holds an endpoint of pasted object obj."""
    k = np.int16(obj + 1)
    if blocker_q[v] == NO_BLOCKER:
        blocker_q[v] = k
    elif blocker_q[v] != k:
        blocker_q[v] = SEVERAL_OBJECTS



# Selects the walk's branch-free steps need. Written as LLVM IR, as numba's conditional
# expressions on floats become branches, which is what they are there to avoid.
def _add_if(predicate: str):
    @intrinsic
    def add_if(typingctx, t, ref, step):
        """t + step if (t predicate ref) else t: a compare and a blend."""
        def codegen(context, builder, signature, args):
            t, ref, step = args
            return builder.select(builder.fcmp_ordered(predicate, t, ref), builder.fadd(t, step), t)
        return t(t, t, t), codegen
    return add_if


add_if_le = _add_if("<=")
add_if_lt = _add_if("<")


@intrinsic
def popcount(typingctx, x):
    """The number of set bits of an unsigned integer, as uint8 (LLVM's ctpop)."""
    def codegen(context, builder, signature, args):
        return builder.trunc(builder.ctpop(args[0]), ir.IntType(8))
    return types.uint8(x), codegen


@intrinsic
def opaque(typingctx, x):
    """x (int64), through an empty inline asm that the optimiser cannot see into (any target: the
    asm is empty). A mask made of a compare otherwise becomes that compare's selects again: the
    planar step's ``sdb & stepped`` becomes a compare and two conditional moves (the != compare's
    parity flag), and the budget's ``bb += stepped`` an and with 1 and a subtraction."""
    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.IntType(64), [ir.IntType(64)])
        return builder.asm(fnty, "", "=r,0", [args[0]], side_effect=False)
    return types.int64(types.int64), codegen


def _prefetch(write: int):
    @intrinsic
    def prefetch(typingctx, array, index):
        """Asks the caches for array[index]'s line (LLVM's prefetch, kept in every level), without
        waiting for it: for loops over lists of voxels, whose iterations are independent but whose
        random loads otherwise wait in turn. Never faults, whatever the address."""
        def codegen(context, builder, signature, args):
            data = context.make_array(signature.args[0])(context, builder, args[0]).data
            ptr = builder.bitcast(builder.gep(data, [args[1]]), ir.IntType(8).as_pointer())
            i32 = ir.IntType(32)
            fnty = ir.FunctionType(ir.VoidType(), [ptr.type, i32, i32, i32])
            # the name for typed pointers (numba 0.59's LLVM 14 needs it), which LLVM 15 and later
            # remangle for their opaque ones
            fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0i8")
            builder.call(fn, [ptr, ir.Constant(i32, write), ir.Constant(i32, 3), ir.Constant(i32, 1)])
            return context.get_dummy_value()
        return types.void(array, index), codegen
    return prefetch


prefetch = _prefetch(0)
prefetch_write = _prefetch(1)  # the line will be written


@intrinsic
def changed_mask(typingctx, new, old):
    """-1 (int64) if new != old, else 0."""
    def codegen(context, builder, signature, args):
        return builder.sext(builder.fcmp_unordered("!=", args[0], args[1]), ir.IntType(64))
    return types.int64(new, new), codegen


# rays binned by direction from their origin (the online pass, Alg. 1's fused kernel)
BIN = math.radians(0.5)
N_AZ = int(round(2 * math.pi / BIN))
N_EL = int(round(math.pi / BIN))
# How far past the angles it bounds a range of bins reaches: 50 times atan2_approx's error (2e-5
# rad) and far more than the walk's (its float32 direction strays under 1e-6 rad from the
# segment's), so a ray still falls in every range that its true direction does. A whole bin's
# margin each side (8.7e-3 rad) would make a voxel's range about three times as many bins at 15 m.
BIN_MARGIN = 1e-3


# Abramowitz & Stegun 4.4.49 on [0, 1], |error| <= 1e-5: atan(a) = a (c1 + c3 a^2 + ... + c9 a^8)
_C1, _C3, _C5, _C7, _C9 = 0.9998660, -0.3302995, 0.1801410, -0.0851330, 0.0208351


@nb.njit(**JIT, inline="always")
def atan2_approx_inlined(y, x):
    """atan2 within 2e-5 rad (a polynomial on the octant), cheaper than libm's, for binning rays
    by direction: every range of bins marked from it reaches BIN_MARGIN past the angles it bounds,
    so a ray still falls in every range that its true direction does."""
    # selects, not branches: the signs and octants of a sweep's successive rays are unpredictable
    ax, ay = abs(x), abs(y)
    big, small = max(ax, ay), min(ax, ay)
    a = small / (big if big > 0.0 else 1.0)  # 0 for the zero vector, whose azimuth is arbitrary
    s = a * a
    r = a * (_C1 + s * (_C3 + s * (_C5 + s * (_C7 + s * _C9))))
    r = 0.5 * math.pi - r if ay > ax else r
    r = math.pi - r if x < 0.0 else r
    return -r if y < 0.0 else r


@nb.njit(**JIT)
def atan2_approx(y, x):
    """:func:`atan2_approx_inlined` as a call, for the callers off the hot loops. The loops over
    every ray's azimuth (:func:`azimuth_bin`) and over the voxels' corners (the online pass's bins)
    inline it: the first vectorises only then (as a call, LLVM leaves it a call per ray in the pass)."""
    return atan2_approx_inlined(y, x)


@nb.njit(**JIT, inline="always")
def azimuth_bin(dx, dy):
    """The azimuth bin (0 .. N_AZ - 1) of the direction (dx, dy)."""
    return min(int((atan2_approx_inlined(dy, dx) + math.pi) / BIN), N_AZ - 1)


# atan2_approx's polynomial and constants in float32, for the scan over every ray's azimuth
_PI_32, _HALF_PI_32, _PER_BIN_32 = np.float32(math.pi), np.float32(math.pi / 2), np.float32(1.0 / BIN)
_C1_32, _C3_32, _C5_32, _C7_32, _C9_32 = (np.float32(c) for c in (_C1, _C3, _C5, _C7, _C9))


@nb.njit(**JIT, inline="always")
def azimuth_bin_32(x, y):
    """:func:`azimuth_bin` of the float32 direction (x, y), in float32: a loop of these runs in
    eight lanes, its conversion to bins included, which float64 has no vector instruction for. The
    rounding adds under 1e-6 rad to the polynomial's 1e-5, so a bin is still that of a direction
    within 2e-5 rad of the ray's, as the bins' margins assume."""
    zero = np.float32(0.0)
    ax, ay = abs(x), abs(y)
    big, small = max(ax, ay), min(ax, ay)
    a = small / (big if big > zero else np.float32(1.0))
    s = a * a
    r = a * (_C1_32 + s * (_C3_32 + s * (_C5_32 + s * (_C7_32 + s * _C9_32))))
    r = _HALF_PI_32 - r if ay > ax else r
    r = _PI_32 - r if x < zero else r
    r = -r if y < zero else r
    return min(np.int32((r + _PI_32) * _PER_BIN_32), np.int32(N_AZ - 1))


@nb.njit(**JIT)
def ray_azimuths(points, origin):
    """The azimuth bin (:func:`azimuth_bin_32`) of every ray from the origin to the points (N,), in
    one scan that vectorises (in float32, faster than in float64): the passes test a ray's bin
    before anything dearer (the online pass computes the elevation only for the rays in a marked
    column of bins, most rays being in none; cheaper than sorting them into the 259,200 bins)."""
    n = points.shape[0]
    ox, oy = np.float32(origin[0]), np.float32(origin[1])
    dx = np.empty(n, np.float32)  # contiguous, so that the second loop vectorises
    dy = np.empty(n, np.float32)
    for i in range(n):
        dx[i] = np.float32(points[i, 0]) - ox
        dy[i] = np.float32(points[i, 1]) - oy
    az = np.empty(n, np.int32)
    for i in range(n):
        az[i] = azimuth_bin_32(dx[i], dy[i])
    return az


@nb.njit(**JIT, inline="always")
def key(coord, inv_res):
    """OctoMap's coordToKey without the tree offset: floor(coordinate / resolution)."""
    return int(math.floor(inv_res * np.float64(coord)))


@nb.njit(**JIT, inline="always")
def end_voxel(px, py, pz, inv_res, lo, dims):
    """Linear index of the voxel holding a point, NO_VOXEL outside the grid."""
    gx = key(px, inv_res) - lo[0]
    gy = key(py, inv_res) - lo[1]
    gz = key(pz, inv_res) - lo[2]
    if gx < 0 or gy < 0 or gz < 0 or gx >= dims[0] or gy >= dims[1] or gz >= dims[2]:
        return NO_VOXEL
    return (gz * dims[1] + gy) * dims[0] + gx


@nb.njit(**JIT)
def object_boxes(pasted, pasted_object, start, stop, res, inv_res, margin, boxes):
    """Per object, the box (x0, y0, z0, x1, y1, z1) of the voxels of its pasted points in rows
    [start, stop), grown by margin; x1 < x0 for an object with no points there."""
    boxes[:, :3] = np.inf
    boxes[:, 3:] = -np.inf
    for i in range(start, stop):
        k = pasted_object[i]
        for a in range(3):
            c = key(pasted[i, a], inv_res)
            boxes[k, a] = min(boxes[k, a], c * res - margin)
            boxes[k, 3 + a] = max(boxes[k, 3 + a], (c + 1) * res + margin)


@nb.njit(**JIT)
def segment_meets_box(ox, oy, oz, px, py, pz, boxes, k):
    """Whether the segment o -> p meets box k (slabs, in float64)."""
    t0, t1 = 0.0, 1.0
    for a in range(3):
        o = ox if a == 0 else (oy if a == 1 else oz)
        d = (px if a == 0 else (py if a == 1 else pz)) - o
        lo, hi = boxes[k, a], boxes[k, 3 + a]
        if d == 0.0:
            if o < lo or o > hi:
                return False
            continue
        ta, tb = (lo - o) / d, (hi - o) / d
        if ta > tb:
            ta, tb = tb, ta
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            return False
    return True


@nb.njit(**JIT)
def segment_meets_boxes(origin, points, i, boxes):
    """Whether ray i's segment meets one of the boxes (of :func:`object_boxes`)."""
    ox, oy, oz = np.float64(origin[0]), np.float64(origin[1]), np.float64(origin[2])
    px, py, pz = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
    for k in range(boxes.shape[0]):
        if boxes[k, 3] >= boxes[k, 0] and segment_meets_box(ox, oy, oz, px, py, pz, boxes, k):
            return True
    return False


# rays_meet_boxes runs in float32 (eight lanes, against four in float64) on boxes grown by 1 mm
# more: each slab parameter it computes is off by under 3e-7 of the box face's distance from the
# origin over the ray's component on that axis (the face's, the direction's and the product's
# roundings), so for boxes within a kilometre of the origin each slab's interval holds the exact
# one, and the test says "meets" wherever segment_meets_box does (the tests check it on random
# rays, on rays to the boxes' corners and along their faces).
_SLAB_GROWTH = 1e-3  # m
_FLAT = np.float32(1e30)  # the reciprocal of an axis the ray does not move on: (lo - o) * _FLAT is +-huge, or 0
_FLAT_BELOW = np.float32(1e-30)  # a direction component smaller than this counts as none


@nb.njit(**JIT)
def rays_meet_boxes(points, start, stop, origin, boxes, meets):
    """meets[j] = whether the segment from the origin to points[start + j] may meet one of the boxes
    (of :func:`object_boxes`), for j < stop - start: :func:`segment_meets_boxes` for a sweep's rays
    at once, in loops without a branch that run in lanes (a box a pass over the rays, their
    directions' reciprocals computed once), in float32 on boxes grown by _SLAB_GROWTH: never false
    where segment_meets_boxes is true, and true beyond it only for rays within about a millimetre
    of a box."""
    n = stop - start
    ox, oy, oz = np.float32(origin[0]), np.float32(origin[1]), np.float32(origin[2])
    one, zero = np.float32(1.0), np.float32(0.0)
    inv = np.empty((3, n), np.float32)
    for j in range(n):
        i = start + j
        dx, dy, dz = np.float32(points[i, 0]) - ox, np.float32(points[i, 1]) - oy, np.float32(points[i, 2]) - oz
        inv[0, j] = one / dx if abs(dx) >= _FLAT_BELOW else _FLAT
        inv[1, j] = one / dy if abs(dy) >= _FLAT_BELOW else _FLAT
        inv[2, j] = one / dz if abs(dz) >= _FLAT_BELOW else _FLAT
    meets[:n] = False
    o64 = (np.float64(ox), np.float64(oy), np.float64(oz))
    for k in range(boxes.shape[0]):
        if boxes[k, 3] < boxes[k, 0]:
            continue  # no points of this object in these rows
        lx, ly, lz = (np.float32(boxes[k, 0] - _SLAB_GROWTH - o64[0]), np.float32(boxes[k, 1] - _SLAB_GROWTH - o64[1]),
                      np.float32(boxes[k, 2] - _SLAB_GROWTH - o64[2]))
        hx, hy, hz = (np.float32(boxes[k, 3] + _SLAB_GROWTH - o64[0]), np.float32(boxes[k, 4] + _SLAB_GROWTH - o64[1]),
                      np.float32(boxes[k, 5] + _SLAB_GROWTH - o64[2]))
        ix, iy, iz = inv[0], inv[1], inv[2]
        for j in range(n):
            ax, bx = lx * ix[j], hx * ix[j]
            ay, by = ly * iy[j], hy * iy[j]
            az, bz = lz * iz[j], hz * iz[j]
            t0 = max(max(zero, min(ax, bx)), max(min(ay, by), min(az, bz)))
            t1 = min(min(one, max(ax, bx)), min(max(ay, by), max(az, bz)))
            meets[j] |= t0 <= t1


# The boxes of the pasted voxels are grown by far more than the walk's rounding (the walked line
# leaves the segment by under 1e-5 m at the grid's corners), so a ray that misses them crosses
# no pasted voxel.
BOX_MARGIN = 0.01


def _visit(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
    """One voxel a ray marks free: into buf; as the stamp free_mark stored into misses when marks
    and buf are None; as bits (free_mark) or'ed onto marks when occ_mark is None, or onto the
    marks that have one of occ_mark's bits when misses and blocker are None; or, with blocker (an
    array), as bits onto marks unless the voxel's blocker entry is set; or not at all, when marks,
    misses and buf are None (_walk_rays then lists the voxels in its rows). Returns whether the
    walk stops there (only the blocker's kind ever does, at a blocked voxel).

    Specialised at compile time on which of marks / occ_mark / blocker / buf are None (see the
    overload). All but buf are idempotent: a voxel visited twice by one ray is marked once.
    """


@overload(_visit, inline="always", jit_options={"error_model": "numpy"})
def _visit_overload(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
    if isinstance(marks, types.NoneType):
        if isinstance(buf, types.NoneType) and isinstance(misses, types.NoneType):
            def nothing(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
                return False  # nothing to mark (_walk_rays' rows list the voxels instead)
            return nothing
        if isinstance(buf, types.NoneType):
            def stamp(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
                misses[np.uint64(idx)] = free_mark  # (a plain store, idempotent)
                return False
            return stamp

        def into_buffer(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
            buf[np.uint64(n)] = idx
            return False
        return into_buffer
    if not isinstance(blocker, types.NoneType):
        def until_blocked(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
            # free_mark's bits onto marks until a voxel whose blocker entry is set: there the walk
            # stops, marking nothing more (a predictable branch: rays are blocked once at most)
            u = np.uint64(idx)
            if blocker[u] != 0:
                return True
            marks[u] |= free_mark
            return False
        return until_blocked

    if isinstance(occ_mark, types.NoneType):
        def set_bits(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
            # one read-modify-write: whether the voxel holds a point is the caller's to apply after
            marks[np.uint64(idx)] |= free_mark
            return False
        return set_bits

    def flag_flagged(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
        # free_mark's bits onto the voxels that have one of occ_mark's (branch-free)
        u = np.uint64(idx)
        f = marks[u]
        marks[u] = f | (free_mark * ((f & occ_mark) != 0))
        return False
    return flag_flagged


@nb.njit(**JIT, inline="always")
def _ray_axes(ox, oy, oz, px, py, pz, sx, sy, sz, res):
    """OctoMap's set-up of the walk of the ray from o to p (float32), whose start voxel's keys are
    sx, sy, sz: the direction (float32, normalised in float32, as octomath::Vector3), each axis'
    step (-1, 0, 1), first tMax and tDelta (float64), and the length (float32, as float64)."""
    dx = px - ox
    dy = py - oy
    dz = pz - oz
    length = np.float32(math.sqrt(np.float64(dx * dx + dy * dy + dz * dz)))
    dx = dx / length
    dy = dy / length
    dz = dz / length
    half = np.float64(np.float32(res * 0.5))
    big = 1.7976931348623157e308
    stx = 1 if dx > 0 else (-1 if dx < 0 else 0)
    sty = 1 if dy > 0 else (-1 if dy < 0 else 0)
    stz = 1 if dz > 0 else (-1 if dz < 0 else 0)
    if stx != 0:
        tx = ((sx + 0.5) * res + stx * half - np.float64(ox)) / np.float64(dx)
        ddx = res / abs(np.float64(dx))
    else:
        tx, ddx = big, big
    if sty != 0:
        ty = ((sy + 0.5) * res + sty * half - np.float64(oy)) / np.float64(dy)
        ddy = res / abs(np.float64(dy))
    else:
        ty, ddy = big, big
    if stz != 0:
        tz = ((sz + 0.5) * res + stz * half - np.float64(oz)) / np.float64(dz)
        ddz = res / abs(np.float64(dz))
    else:
        tz, ddz = big, big
    return dx, dy, dz, stx, sty, stz, tx, ty, tz, ddx, ddy, ddz, np.float64(length)


@nb.njit(**JIT, inline="always")
def walk(ox, oy, oz, px, py, pz, res, inv_res, lo, dims, marks, occ_mark, free_mark, misses, blocker, buf):
    """Walks one ray from the origin o to the point p over the voxels it marks free.

    All six coordinates are float32. The voxels are the in-grid ones among the origin's voxel and
    every voxel crossed before the end voxel (OctoMap's ``computeRayKeys``); none when o and p
    share a voxel. Each is passed to :func:`_visit` (buf; or free_mark and misses, a stamp; or
    marks and free_mark, with occ_mark given or None; or marks, free_mark and blocker; the unused
    ones are None, which numba prunes at compile time). Returns the number of those voxels (the
    visits other than buf's may see one of them twice), or -1 when a voxel's blocker entry stopped
    the ray there (the voxels before it marked, none after).

    One function of 190 lines, not phases: its fast and planar loops share the ray's state in
    registers, and a call between them would pass it through memory on every ray.
    """
    sx, sy, sz = key(ox, inv_res), key(oy, inv_res), key(oz, inv_res)
    ex, ey, ez = key(px, inv_res), key(py, inv_res), key(pz, inv_res)
    if sx == ex and sy == ey and sz == ez:
        return 0
    dx, dy, dz, stx, sty, stz, tx, ty, tz, ddx, ddy, ddz, flen = _ray_axes(ox, oy, oz, px, py, pz, sx, sy, sz, res)

    nx, ny, nz = dims[0], dims[1], dims[2]
    gx, gy, gz = sx - lo[0], sy - lo[1], sz - lo[2]
    egx, egy, egz = ex - lo[0], ey - lo[1], ez - lo[2]
    # axes on which the ray is outside the grid; leaving the grid (or never entering) ends the walk
    n_out = 0
    if gx < 0 or gx >= nx:
        if (gx < 0 and stx <= 0) or (gx >= nx and stx >= 0):
            return 0
        n_out += 1
    if gy < 0 or gy >= ny:
        if (gy < 0 and sty <= 0) or (gy >= ny and sty >= 0):
            return 0
        n_out += 1
    if gz < 0 or gz >= nz:
        if (gz < 0 and stz <= 0) or (gz >= nz and stz >= 0):
            return 0
        n_out += 1
    exit_x = nx if stx > 0 else -1  # the key at which the walk leaves the grid on each axis
    exit_y = ny if sty > 0 else -1
    exit_z = nz if stz > 0 else -1
    enter_x = 0 if stx > 0 else nx - 1  # and at which it enters it, from outside
    enter_y = 0 if sty > 0 else ny - 1
    enter_z = 0 if stz > 0 else nz - 1
    idx = (gz * ny + gy) * nx + gx
    sdx, sdy, sdz = stx, sty * nx, stz * nx * ny
    n = 0
    remaining = abs(ex - sx) + abs(ey - sy) + abs(ez - sz)
    if n_out == 0:
        if _visit(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
            return -1  # a blocked voxel: stopped there
        n = 1
        # The fast phase. From inside the grid, until the last steps before the end voxel, only
        # leaving the grid can stop the walk (the stopping rules fire only within a voxel or two
        # of the end), so each axis gets a budget of steps to the grid's face and a step tests
        # only the budget of the axis it takes; z, the rare axis of a LiDAR's rays, is tested
        # first (tz <= min(tx, ty) is OctoMap's choice of z). The visits first go through the
        # branch-free loop below; the last steps go through the full loop at the end.
        far = remaining + 1
        bx = (nx - gx if stx > 0 else gx + 1) if stx != 0 else far
        by = (ny - gy if sty > 0 else gy + 1) if sty != 0 else far
        bz = (nz - gz if stz > 0 else gz + 1) if stz != 0 else far
        # The planar steps go branch-free (the x-or-y choice is what the CPU mispredicts). Per
        # step of the major planar axis a (the larger of |dx|, |dy|), the minor axis b steps
        # first or not (a blend on its tMax) and the voxel is visited either way (again, when b
        # did not step: the marking visits are idempotent, and the buffer's count does not
        # advance); then a steps. With b's crossings farther apart than a's by a margin over
        # rounding, b cannot cross twice or tie between two of a's, so OctoMap's choice is a's
        # after b's step. z, rare, is tested by a predictable branch and taken by the full rule.
        # a stops 2 voxels before the end key (the stopping rules cannot fire farther than a
        # voxel from it) and one step before leaving the grid; b and z may leave it.
        x_major = abs(dx) >= abs(dy)
        if x_major:
            ta, dda, sda, ba, tb, ddb, sdb, bb = tx, ddx, sdx, bx, ty, ddy, sdy, by
            major_steps = min(bx - 1, abs(ex - sx) - 2)
        else:
            ta, dda, sda, ba, tb, ddb, sdb, bb = ty, ddy, sdy, by, tx, ddx, sdx, bx
            major_steps = min(by - 1, abs(ey - sy) - 2)
        if major_steps > 0 and ddb - dda > 1e-9 * (flen + ddb + 1.0):
            steps = 0
            k = 0
            while k < major_steps:
                if tz <= ta:  # z comes before a: z or b, by OctoMap's rule
                    if tz <= tb:
                        tz += ddz
                        idx += sdz
                        bz -= 1
                        if bz == 0:
                            return n
                    else:  # tb < tz <= ta
                        tb += ddb
                        idx += sdb
                        bb -= 1
                        if bb == 0:
                            return n
                    steps += 1
                    if _visit(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
                        return -1  # a blocked voxel: stopped there
                    n += 1
                    continue
                # b first where its tMax is smaller; a tie goes to the later axis (y)
                tb_next = add_if_le(tb, ta, ddb) if x_major else add_if_lt(tb, ta, ddb)
                stepped = opaque(changed_mask(tb_next, tb))  # -1 or 0, an integer for and / add
                tb = tb_next
                bb += stepped
                if bb == 0:
                    return n
                idx += sdb & stepped
                if _visit(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
                    return -1  # a blocked voxel: stopped there
                n -= stepped
                ta += dda
                idx += sda
                k += 1
                steps -= stepped
                if _visit(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
                    return -1  # a blocked voxel: stopped there
                n += 1
            remaining -= steps + k
            ba -= k
            if x_major:
                tx, bx, ty, by = ta, ba, tb, bb
            else:
                ty, by, tx, bx = ta, ba, tb, bb
        while remaining > 4:
            if tz <= min(tx, ty):
                tz += ddz
                idx += sdz
                bz -= 1
                if bz == 0:
                    return n  # left the grid
            elif tx < ty:
                tx += ddx
                idx += sdx
                bx -= 1
                if bx == 0:
                    return n
            else:
                ty += ddy
                idx += sdy
                by -= 1
                if by == 0:
                    return n
            remaining -= 1
            if _visit(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
                return -1  # a blocked voxel: stopped there
            n += 1
        if stx != 0:
            gx = nx - bx if stx > 0 else bx - 1
        if sty != 0:
            gy = ny - by if sty > 0 else by - 1
        if stz != 0:
            gz = nz - bz if stz > 0 else bz - 1
    while True:
        # OctoMap's choice of axis: the smallest tMax, ties going to the later axis
        if tx < ty and tx < tz:
            tx += ddx
            gx += stx
            idx += sdx
            if gx == exit_x:
                break
            if gx == enter_x:
                n_out -= 1
        elif not tx < ty and ty < tz:
            ty += ddy
            gy += sty
            idx += sdy
            if gy == exit_y:
                break
            if gy == enter_y:
                n_out -= 1
        else:
            tz += ddz
            gz += stz
            idx += sdz
            if gz == exit_z:
                break
            if gz == enter_z:
                n_out -= 1
        remaining -= 1
        # the two stopping rules can only fire within a voxel or two of the end (remaining counts
        # the steps to the end voxel until the walk overshoots it, then goes negative)
        if remaining <= 3:
            if remaining == 0 and gx == egx and gy == egy and gz == egz:
                break  # reached the end voxel
            if min(tx, min(ty, tz)) > flen:
                break  # passed the endpoint without entering its voxel (rounding)
        if n_out == 0:
            if _visit(idx, n, marks, occ_mark, free_mark, misses, blocker, buf):
                return -1  # a blocked voxel: stopped there
            n += 1
    return n


# The lane walk's state word: the voxel's index above three budget fields of LANE_FIELD bits, the
# steps left to the grid's face on x, y and z less one. A step adds its axis' constant (the index's
# step, less one in that axis' field), so a field that was 0 borrows from the next: its top bit
# set says the ray has left the grid (and, as that field reads negative, the fields above are then
# no longer exact, which no longer matters).
LANE_FIELD = 13
LANE_INDEX_SHIFT = 3 * LANE_FIELD + 1
LANE_FAR = (1 << (LANE_FIELD - 1)) - 1  # the budget of an axis the ray does not move on (never spent)
LANE_SIGNS = (1 << (LANE_FIELD - 1)) | (1 << (2 * LANE_FIELD - 1)) | (1 << (3 * LANE_FIELD - 1))


@nb.njit(**JIT, inline="always")
def lanes_fit(dims):
    """Whether the lane walk's state word holds a grid of these dims (x, y, z): each axis' budget
    in a field, the voxel's index in the bits above them (positive). Else _walk_rays walks each ray
    alone."""
    return (max(dims[0], max(dims[1], dims[2])) <= LANE_FAR + 1
            and dims[0] * dims[1] * dims[2] < 1 << (63 - LANE_INDEX_SHIFT))


LANE_BLOCK = 64  # rays set up at once, in a loop that LLVM vectorises


@nb.njit(**JIT, inline="always")
def _lane_block(ox, oy, oz, sx, sy, sz, qx, qy, qz, n, res, inv_res, lx, ly, lz, nx, ny, nz, t_out, w_out):
    """The lane walk's start of the n rays from o to (qx, qy, qz)[:n] (o's voxel (sx, sy, sz) in the
    grid), a ray a column: into t_out (7, n) tMax and tDelta (x y z) and the length; into w_out
    (6, n) the state word at the start voxel, the word's step on each axis, the end voxel's index
    (-1 outside the grid, which the ray leaves first), and 1 for a ray that marks something (its
    end voxel is not its start voxel), else 0. One loop without a branch, whose divisions LLVM
    does four at a time: faster than setting a ray up as its lane takes it."""
    gx, gy, gz = sx - lx, sy - ly, sz - lz
    start_word = ((gz * ny + gy) * nx + gx) << LANE_INDEX_SHIFT
    for j in range(n):
        px, py, pz = qx[j], qy[j], qz[j]
        ex, ey, ez = key(px, inv_res), key(py, inv_res), key(pz, inv_res)
        _, _, _, stx, sty, stz, tx, ty, tz, ddx, ddy, ddz, flen = _ray_axes(ox, oy, oz, px, py, pz, sx, sy, sz, res)
        bx = (nx - gx if stx > 0 else gx + 1) if stx != 0 else LANE_FAR
        by = (ny - gy if sty > 0 else gy + 1) if sty != 0 else LANE_FAR
        bz = (nz - gz if stz > 0 else gz + 1) if stz != 0 else LANE_FAR
        # end_voxel's index, from the keys taken here and the grid as scalars: end_voxel itself
        # (lo and dims read from arrays in the loop) makes the walk slower
        egx, egy, egz = ex - lx, ey - ly, ez - lz
        inside = (egx >= 0) & (egy >= 0) & (egz >= 0) & (egx < nx) & (egy < ny) & (egz < nz)
        t_out[0, j], t_out[1, j], t_out[2, j] = tx, ty, tz
        t_out[3, j], t_out[4, j], t_out[5, j], t_out[6, j] = ddx, ddy, ddz, flen
        w_out[0, j] = start_word | (bx - 1) | ((by - 1) << LANE_FIELD) | ((bz - 1) << (2 * LANE_FIELD))
        w_out[1, j] = (stx << LANE_INDEX_SHIFT) - 1
        w_out[2, j] = ((sty * nx) << LANE_INDEX_SHIFT) - (1 << LANE_FIELD)
        w_out[3, j] = ((stz * nx * ny) << LANE_INDEX_SHIFT) - (1 << (2 * LANE_FIELD))
        w_out[4, j] = (egz * ny + egy) * nx + egx if inside else -1
        w_out[5, j] = (ex != sx) | (ey != sy) | (ez != sz)


@nb.njit(**JIT, inline="always")
def _blend_column(rows, one, block, j):
    """The lane walk's refill: rows (R, LANES) get column j of block (>= R rows) in the lane of the
    mask one, row by row as whole vectors, so that the vector loop's loads of the rows read what
    these stores wrote (a lane's values written one by one stall those wide loads until the narrow
    stores have left). The state held in registers across the refill instead makes LLVM spill it
    inside the blocker walk's vector loop, which slows the blocked walk (the plain walk is the same
    either way; figures: bench/README.md)."""
    for r in range(rows.shape[0]):
        lanes.store(rows, r, lanes.pick(one, lanes.splat(block[r, j]), lanes.load(rows, r)))


@nb.njit(**JIT, inline="always")
def _block_step(tx, ty, tz, ddx, ddy, ddz, flen, w, wx, wy, wz, end):
    """One step of a ray of a block by the lane walk's rule (as the lanes take it, without a
    branch): its tMax and word after it, the step's code (2 * axis, + 1 for a positive step), and
    whether the ray stopped (out of the grid, at its end voxel, or past its endpoint)."""
    x_before_y = tx < ty
    on_x = x_before_y & (tx < tz)
    on_y = (not x_before_y) & (ty < tz)
    tx += ddx if on_x else 0.0
    ty += ddy if on_y else 0.0
    tz += 0.0 if on_x | on_y else ddz
    step = wx if on_x else (wy if on_y else wz)
    w += step
    stopped = ((w & LANE_SIGNS) != 0) | ((w >> LANE_INDEX_SHIFT) == end) | (flen < min(min(tx, ty), tz))
    code = (0 if on_x else (2 if on_y else 4)) + (step > 0)
    return tx, ty, tz, w, code, stopped


@nb.njit(**JIT, inline="always")
def _near_steps(n, t_block, w_block, near):
    """The n rays set up by :func:`_lane_block` moved past their first two voxels, by the lane
    walk's rule: the start voxel, which they all share, and one of its six neighbours. near gets
    bit 6 if a ray starts (marks its start voxel), bit c where a ray's second voxel is the
    neighbour its first step (code c, :func:`_block_step`) leads to; a ray that stops within the
    two is marked as marking nothing more (w_block[5, j] = 0). Returns near. One loop without a
    branch, over the block's columns."""
    for j in range(n):
        ddx, ddy, ddz, flen = t_block[3, j], t_block[4, j], t_block[5, j], t_block[6, j]
        wx, wy, wz, end, live = w_block[1, j], w_block[2, j], w_block[3, j], w_block[4, j], w_block[5, j]
        tx, ty, tz, w, code, stopped = _block_step(t_block[0, j], t_block[1, j], t_block[2, j], ddx, ddy, ddz, flen,
                                                   w_block[0, j], wx, wy, wz, end)
        near |= (live << 6) | ((live & (not stopped)) << code)
        live &= not stopped
        tx, ty, tz, w, _, stopped = _block_step(tx, ty, tz, ddx, ddy, ddz, flen, w, wx, wy, wz, end)
        t_block[0, j], t_block[1, j], t_block[2, j] = tx, ty, tz
        w_block[0, j] = w
        w_block[5, j] = live & (not stopped)
    return near


def _ray_numbers(rays, stop):
    """rays, or for None (the rays are the points) 0, 1, ..., stop - 1."""


@overload(_ray_numbers, inline="always", jit_options={"error_model": "numpy"})
def _ray_numbers_overload(rays, stop):
    if isinstance(rays, types.NoneType):
        return lambda rays, stop: np.arange(np.int64(stop))
    return lambda rays, stop: rays


def _flat_rows(rows):
    """rows as one flat array and its row width, or an empty array and 0 for None."""


@overload(_flat_rows, inline="always", jit_options={"error_model": "numpy"})
def _flat_rows_overload(rows):
    if isinstance(rows, types.NoneType):
        return lambda rows: (np.zeros(0, np.int64), 0)
    return lambda rows: (rows.reshape(-1), rows.shape[1])


@nb.njit(**JIT)
def _walk_each(ox, oy, oz, points, rays, start, stop, res, inv_res, lo, dims, marks, occ_mark, free_mark, misses,
               blocker, blocked, rows):
    """:func:`_walk_rays` by :func:`walk`, ray by ray, to points[rays[k]] for k in [start, stop)
    (rays an array here, the bounds int64: see _walk_rays). A call, not inlined: the kernels that
    inline _walk_rays compile faster without a second copy of the walk."""
    total = 0
    for k in range(start, stop):
        i = rays[k]
        if rows is not None:
            n = walk(ox, oy, oz, points[i, 0], points[i, 1], points[i, 2], res, inv_res, lo, dims, None, 0, 0, None,
                     None, rows[k - start, 1:])
            rows[k - start, 0] = n
            total += n
            continue
        n = walk(ox, oy, oz, points[i, 0], points[i, 1], points[i, 2], res, inv_res, lo, dims, marks, occ_mark,
                 free_mark, misses, blocker, None)
        if blocker is not None and n < 0:
            blocked[k] = True
            continue
        total += n
    return total


@nb.njit(**JIT, inline="always")
def _mark_near(near, gx, gy, gz, nx, ny, marks, occ_mark, free_mark, misses):
    """The voxels near records (:func:`_near_steps`) around the start voxel (gx, gy, gz) marked."""
    start = (gz * ny + gy) * nx + gx
    if near & 64:
        _visit(start, 0, marks, occ_mark, free_mark, misses, None, None)
    for code in range(6):
        if near & (1 << code):
            size = 1 if code < 2 else (nx if code < 4 else nx * ny)
            _visit(start + (size if code & 1 else -size), 0, marks, occ_mark, free_mark, misses, None, None)


@nb.njit(**JIT, inline="always")
def _walk_rays(ox, oy, oz, points, rays, start, stop, res, inv_res, lo, dims, marks, occ_mark, free_mark, misses,
               blocker, blocked, rows=None, near_once=False):
    """:func:`walk` of the rays from the origin o (float32) to points[rays[k]] for k in [start,
    stop) (rays None: to points[k]); callers take the named entry points below (walk_marking, ...).
    One function, not phases, as :func:`walk`: the lanes' vectors stay in registers across the
    refill and the vector loop. For the marking visits only (marks and free_mark, with occ_mark
    given or None; or the stamp free_mark into misses), which are idempotent and commute: the same
    voxels are marked as by walk, ray by ray. Returns the number of visits (the sum of walk's; not
    defined with a blocker, which no caller counts). With blocker (an array; occ_mark and misses
    None), a ray stops at the first voxel whose blocker entry is set, marking nothing there or
    after, and blocked[k] is set (as walk returns -1 for it); the other rays' entries are left as
    they are. With rows (int32 (stop - start, >= nx + ny + nz + 4); marks, misses and blocker
    None), nothing is marked: ray k's voxels are listed in rows[k - start, 1:] in order, as
    :func:`trace` lists them, and their count is rows[k - start, 0] (see :func:`trace_rays`).
    With near_once (marking visits without a blocker only), the voxels of each ray's first two
    steps (the start voxel, o's, and one of its six neighbours) are gathered and marked once at the
    end, not ray after ray, and not counted (the fallback below marks them as it goes): threads that
    walk the rays of one origin into one volume otherwise all write those voxels' cache lines, which
    then pass from core to core where the cores share no cache (figures: bench/README.md).

    lanes.LANES rays are walked at once (8 with AVX-512, else 4), one per lane of a vector
    (:mod:`wysiwyg.pipeline.lanes`), by OctoMap's rule on every step without a branch: each lane
    takes the axis of the smallest tMax (ties to the later axis) and stops on leaving the grid, at
    its end voxel, or past its endpoint (OctoMap's two rules, tested on every step as OctoMap
    does). A lane whose ray stopped takes the next ray (:func:`_blend_column`); the loop leaves the
    vector code only then. Where the state word cannot hold the grid
    (:func:`lanes_fit`), and for rays from outside the grid, each ray is walked alone. The caller
    is compiled with IEEE division (``JIT``'s error_model="numpy"): the rays are set up in blocks
    without a branch, so a ray that ends in its start voxel is divided by its length, maybe zero,
    before it is skipped.

    The lanes are faster than :func:`walk` ray by ray, whose branches on the rarer axes' crossings
    the CPU mispredicts, and eight lanes cost little more than four: a step's chain of compares and
    adds is what bounds the vector loop, and it is the same for 8 rays as for 4 (figures:
    bench/README.md)."""
    if not lanes_fit(dims) or end_voxel(ox, oy, oz, inv_res, lo, dims) == NO_VOXEL:
        # the rays as an array and the bounds as int64 whatever the caller passes: one compile of
        # the fallback (a whole walk) per kind of visit, not one per caller
        return _walk_each(ox, oy, oz, points, _ray_numbers(rays, stop), np.int64(start), np.int64(stop), res, inv_res,
                          lo, dims, marks, occ_mark, free_mark, misses, blocker, blocked, rows)
    if rows is not None:
        rows[:stop - start, 0] = 0  # (a ray that ends in its start voxel, or never enters the grid, lists none)
    listed, width = _flat_rows(rows)
    at = np.zeros(LANES, np.uint64)  # with rows: where in listed each lane's next voxel goes
    lx, ly, lz, nx, ny, nz = lo[0], lo[1], lo[2], dims[0], dims[1], dims[2]
    sx, sy, sz = key(ox, inv_res), key(oy, inv_res), key(oz, inv_res)
    t_block = np.empty((7, LANE_BLOCK), np.float64)
    w_block = np.empty((6, LANE_BLOCK), np.int64)
    qx, qy, qz = np.empty(LANE_BLOCK, np.float32), np.empty(LANE_BLOCK, np.float32), np.empty(LANE_BLOCK, np.float32)
    n_block = pos = 0
    block_start = start
    # the lanes' state between passes of the vector loop, a lane a column: tx ty tz, ddx ddy ddz and
    # the length; the word, its steps on x y z and the end voxel
    t_rows = np.zeros((7, LANES), np.float64)
    w_rows = np.zeros((5, LANES), np.int64)
    visit = np.empty((1, LANES), np.int64)
    kill = np.zeros((1, LANES), np.int64)  # -1 where the lane's ray met a blocker
    ray_of = np.full(LANES, -1, np.int64)  # the lane's ray, as its k (-1: none yet)
    signs = lanes.splat(LANE_SIGNS)
    near = 0  # with near_once: which of the start voxel and its neighbours the rays visited
    total = 0
    k = start
    live = LANES
    live_bits = (1 << LANES) - 1
    to_load = live_bits  # the lanes whose ray stopped (at first: all)
    while True:
        # the lanes whose ray stopped take the next ray that goes through them
        to_load &= live_bits
        while to_load:
            lane = 0
            while not (to_load >> lane) & 1:
                lane += 1
            to_load &= to_load - 1
            if rows is not None and ray_of[lane] >= 0:  # the count of the ray it listed
                row = np.uint64((ray_of[lane] - start) * width)
                listed[row] = np.int64(at[lane] - row) - 1
            loaded = False
            while True:
                if pos == n_block:
                    if k >= stop:
                        break
                    n_block = min(LANE_BLOCK, stop - k)
                    block_start = k
                    for j in range(n_block):
                        i = k + j if rays is None else rays[k + j]
                        qx[j], qy[j], qz[j] = points[i, 0], points[i, 1], points[i, 2]
                    _lane_block(ox, oy, oz, sx, sy, sz, qx, qy, qz, n_block, res, inv_res, lx, ly, lz, nx, ny, nz,
                                t_block, w_block)
                    if near_once:
                        near = _near_steps(n_block, t_block, w_block, near)
                    k += n_block
                    pos = 0
                j = pos
                pos += 1
                if w_block[5, j] == 0:
                    continue
                one = lanes.lane_mask(lane)
                _blend_column(t_rows, one, t_block, j)
                _blend_column(w_rows, one, w_block, j)
                ray_of[lane] = block_start + j
                if rows is not None:
                    at[lane] = np.uint64((ray_of[lane] - start) * width + 1)
                loaded = True
                break
            if not loaded:
                live_bits &= ~(1 << lane)
                live -= 1
        if live == 0:
            if near_once:
                _mark_near(near, sx - lx, sy - ly, sz - lz, nx, ny, marks, occ_mark, free_mark, misses)
            return total
        if live < LANES:  # the lanes left without a ray repeat a live one's (the visits are idempotent)
            src = 0
            while not (live_bits >> src) & 1:
                src += 1
            for lane in range(LANES):
                if not (live_bits >> lane) & 1:
                    for r in range(7):
                        t_rows[r, lane] = t_rows[r, src]
                    for r in range(5):
                        w_rows[r, lane] = w_rows[r, src]
                    ray_of[lane] = ray_of[src]
                    at[lane] = at[src]
        TX, TY, TZ = lanes.load(t_rows, 0), lanes.load(t_rows, 1), lanes.load(t_rows, 2)
        DX, DY, DZ = lanes.load(t_rows, 3), lanes.load(t_rows, 4), lanes.load(t_rows, 5)
        LENGTH = lanes.load(t_rows, 6)
        W, SX, SY, SZ, END = (lanes.load(w_rows, 0), lanes.load(w_rows, 1), lanes.load(w_rows, 2),
                              lanes.load(w_rows, 3), lanes.load(w_rows, 4))
        while True:
            # the voxel each lane is in (a new ray's: its start voxel), then one step by OctoMap's rule
            lanes.store(visit, 0, lanes.shift_right(W, LANE_INDEX_SHIFT))
            if rows is not None:  # listed (a lane that repeats another's ray writes the same slots)
                for lane in range(LANES):
                    listed[at[lane]] = visit[0, lane]
                    at[lane] += np.uint64(1)
            elif blocker is None:
                for lane in range(LANES):
                    _visit(visit[0, lane], 0, marks, occ_mark, free_mark, misses, None, None)
            else:
                for lane in range(LANES):
                    if _visit(visit[0, lane], 0, marks, occ_mark, free_mark, misses, blocker, None):
                        kill[0, lane] = -1  # stopped here: marks nothing more
                        blocked[ray_of[lane]] = True
            total += live
            x_before_y = lanes.less(TX, TY)
            on_x = lanes.both(x_before_y, lanes.less(TX, TZ))
            on_y = lanes.where_not(x_before_y, lanes.less(TY, TZ))
            TX = lanes.add(TX, lanes.where(on_x, DX))
            TY = lanes.add(TY, lanes.where(on_y, DY))
            TZ = lanes.add(TZ, lanes.where_not(lanes.either(on_x, on_y), DZ))
            W = lanes.add(W, lanes.pick(on_x, SX, lanes.pick(on_y, SY, SZ)))
            # stopped: out of the grid, at the end voxel, or past the endpoint
            at_end = lanes.equal(lanes.shift_right(W, LANE_INDEX_SHIFT), END)
            past_end = lanes.less(LENGTH, lanes.minimum(lanes.minimum(TX, TY), TZ))
            stopped = lanes.either(lanes.either(lanes.both(W, signs), at_end), past_end)
            if blocker is not None:
                stopped = lanes.either(stopped, lanes.load(kill, 0))
            if lanes.any_set(stopped):
                break
        lanes.store(t_rows, 0, TX)
        lanes.store(t_rows, 1, TY)
        lanes.store(t_rows, 2, TZ)
        lanes.store(w_rows, 0, W)
        to_load = lanes.lane_bits(stopped)
        kill[0, :] = 0  # the killed lanes stopped: they take new rays


class KernelGrid(NamedTuple):
    """A grid as the walks take it."""

    res: float  # the voxel's edge, m
    inv_res: float  # 1 / res, the factor of a coordinate's key (OctoMap's)
    lo: np.ndarray  # int64 (3,): the lower corner's key, x y z
    dims: np.ndarray  # int64 (3,): voxels along x y z


# The walks of many rays from one origin, by what they do to each voxel a ray marks free. Every
# one walks the rays from origin (float32 (3,)) to points[rays[k]] for k in [start, stop) (rays
# None: points[k]) as :func:`_walk_rays` does, lanes.LANES at a time, and returns the number of
# visits (not defined for the blocked walk).

@nb.njit(**JIT, inline="always")
def walk_marking(origin, points, rays, start, stop, grid, marks, free_bits, near_once=False):
    """marks[v] |= free_bits. With near_once the voxels of every ray's first two steps are marked
    once at the end, not ray by ray (threads sharing one volume; see :func:`_walk_rays`)."""
    return _walk_rays(origin[0], origin[1], origin[2], points, rays, start, stop, grid.res, grid.inv_res, grid.lo,
                      grid.dims, marks=marks, occ_mark=None, free_mark=free_bits, misses=None, blocker=None,
                      blocked=None, near_once=near_once)


@nb.njit(**JIT, inline="always")
def walk_marking_where(origin, points, rays, start, stop, grid, marks, where_bits, free_bits):
    """marks[v] |= free_bits where marks[v] already holds one of where_bits."""
    return _walk_rays(origin[0], origin[1], origin[2], points, rays, start, stop, grid.res, grid.inv_res, grid.lo,
                      grid.dims, marks=marks, occ_mark=where_bits, free_mark=free_bits, misses=None, blocker=None,
                      blocked=None)


@nb.njit(**JIT, inline="always")
def walk_stamping(origin, points, rays, start, stop, grid, stamps, stamp):
    """stamps[v] = stamp (a plain store: the voxels some ray of this pass marked free)."""
    return _walk_rays(origin[0], origin[1], origin[2], points, rays, start, stop, grid.res, grid.inv_res, grid.lo,
                      grid.dims, marks=None, occ_mark=None, free_mark=stamp, misses=stamps, blocker=None,
                      blocked=None)


@nb.njit(**JIT, inline="always")
def walk_until_blocked(origin, points, rays, start, stop, grid, marks, free_bits, blocker, blocked):
    """marks[v] |= free_bits up to the first voxel whose blocker entry is set (blocker[v] !=
    NO_BLOCKER): the ray stops there, marking nothing more, and blocked[k] is set; the other
    rays' entries of blocked are left as they are."""
    return _walk_rays(origin[0], origin[1], origin[2], points, rays, start, stop, grid.res, grid.inv_res, grid.lo,
                      grid.dims, marks=marks, occ_mark=None, free_mark=free_bits, misses=None, blocker=blocker,
                      blocked=blocked)


@nb.njit(**JIT)
def trace(ox, oy, oz, px, py, pz, res, inv_res, lo, dims, buf):
    """The voxels a ray marks free, in order from the sensor, written to buf; returns their count.
    A call, not inlined: a copy of the walk in each of the six callers makes their cold compile
    much longer, and the loader's items time the same either way (bench/loader_bench.py; figures:
    bench/README.md)."""
    return walk(ox, oy, oz, px, py, pz, res, inv_res, lo, dims, None, 0, 0, None, None, buf)



@nb.njit(**JIT)
def trace_rays(ox, oy, oz, points, rays, start, stop, res, inv_res, lo, dims, rows):
    """:func:`trace` of the rays to points[rays[k]] for k in [start, stop), LANES at a time (as
    :func:`_walk_rays`): ray k's voxels into rows[k - start, 1:] (:func:`ray_rows`), their count
    into rows[k - start, 0]; returns the total. A call, not inlined, as trace. Faster than trace
    ray by ray, every ray listed and its voxels read."""
    return _walk_rays(ox, oy, oz, points, rays, start, stop, res, inv_res, lo, dims, marks=None, occ_mark=None,
                      free_mark=0, misses=None, blocker=None, blocked=None, rows=rows)


@nb.njit(**JIT)
def ray_rows(n_rays, dims):
    """Scratch for :func:`trace_rays` of n_rays rays: a count and up to nx + ny + nz + 3 voxels each.
    int32, as the online pass's lists of voxels (its only caller): half the bytes of int64 in
    cache, which makes that pass faster."""
    return np.empty((n_rays, dims[0] + dims[1] + dims[2] + 4), dtype=np.int32)


@nb.njit(**JIT)
def ray_buffer(dims):
    """Scratch for one ray's voxels: a walk visits at most nx + ny + nz + 3 of them (dims (3,) int64)."""
    return np.empty(dims[0] + dims[1] + dims[2] + 3, dtype=np.int64)


@ngjit
def count_non_finite(points):
    """How many of the points (N, >=3) have an x, y or z that is not finite. Without a branch:
    x * 0 is 0 for a finite x and NaN for an infinite or NaN one, and NaN stays NaN in a sum
    (faster than a test of each coordinate in turn, or than times an int 0, whose products are
    float64)."""
    bad = 0
    zero = points.dtype.type(0)
    for i in range(points.shape[0]):
        s = points[i, 0] * zero + points[i, 1] * zero + points[i, 2] * zero
        bad += s != s
    return bad


def as_points(points: np.ndarray, what: str, check_finite: bool = True) -> np.ndarray:
    """Points (N, >=3) as the kernels read them: float32, C-contiguous, x y z finite. The kernels
    read only the first three columns, so an array that is already float32 and C-contiguous is
    passed on as it is (no copy: sweeps are read as float32 (N, 5)). ``check_finite=False`` leaves the
    finiteness to a kernel that checks it in a pass it makes anyway (and raises as this does)."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{what} must be an (N, >=3) array, got shape {arr.shape}")
    if arr.dtype != np.float32 or not arr.flags.c_contiguous:
        arr = np.ascontiguousarray(arr[:, :3], dtype=np.float32)
    if not check_finite:
        return arr
    bad = int(count_non_finite(arr))
    if bad:
        raise ValueError(f"{what} holds {bad} non-finite points; drop them before casting")
    return arr


def as_origin(origin: np.ndarray) -> np.ndarray:
    o = np.asarray(origin, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or not np.isfinite(o).all():
        raise ValueError(f"a sensor origin must be 3 finite numbers, got {origin!r}")
    return o.astype(np.float32)


def grid_args(grid: Grid) -> tuple[float, np.ndarray, np.ndarray]:
    return float(grid.voxel), grid.lower_key, grid.dims_xyz


def kernel_grid(grid: Grid) -> KernelGrid:
    """The grid as the walks take it."""
    res, lo, dims = grid_args(grid)
    return KernelGrid(res, 1.0 / res, lo, dims)
