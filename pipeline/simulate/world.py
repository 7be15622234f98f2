"""Scene layout of the synthetic street world: static structure, actors and the ego route.

Everything here is in the *street frame*: x along the street (the ego drives towards +x),
y across it (right-hand traffic: the ego's lanes are at negative y), z up, ground at z = 0.
The writer maps the street frame to the global frame with one rotation and offset per scene.

Cross-section of the street (y in metres)::

    +15 ..        buildings (set back 0-10)  -15 ..  buildings; a taller row 30-45 m further,
                  side streets a block apart, lined with buildings to 90 m (the far field)
    +14.2         walls / fences            -14.2   walls / fences
    +10 .. +14    sidewalk, poles at +10.5  -10 .. -14
    +8.6          parking strip             -8.6    parking strip, work zone
    +6.7          bike lane (-x)            -6.7    bike lane (+x), cones at the work zone
    +4.8, +1.6    lanes driving -x          -1.6, -4.8  lanes driving +x (ego at -1.6)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from wysiwyg.pipeline.classes import DETECTION_CLASSES

# Mean size (w, l, h) in metres and detection class of each category used (nuScenes-like).
CATEGORY_SIZES: dict[str, tuple[float, float, float]] = {
    "vehicle.car": (1.95, 4.61, 1.72),
    "vehicle.truck": (2.46, 6.74, 2.73),
    "vehicle.bus.rigid": (2.94, 11.19, 3.47),
    "vehicle.bus.bendy": (2.94, 17.5, 3.40),
    "vehicle.trailer": (2.90, 12.0, 3.80),
    "vehicle.construction": (2.73, 6.38, 3.13),
    "human.pedestrian.adult": (0.66, 0.73, 1.76),
    "human.pedestrian.child": (0.50, 0.50, 1.20),
    "human.pedestrian.construction_worker": (0.70, 0.75, 1.78),
    "vehicle.motorcycle": (0.76, 2.10, 1.44),
    "vehicle.bicycle": (0.60, 1.68, 1.27),
    "movable_object.trafficcone": (0.40, 0.40, 1.06),
    "movable_object.barrier": (2.49, 0.49, 0.98),
}


# Materials: index into the reflectivity table of the LiDAR model.
GROUND, BUILDING, WALL, POLE, VEHICLE, PERSON, CYCLE, CONE, BARRIER = range(9)
_ACTOR_MATERIAL = {
    "vehicle.car": VEHICLE,
    "vehicle.truck": VEHICLE,
    "vehicle.bus.rigid": VEHICLE,
    "vehicle.bus.bendy": VEHICLE,
    "vehicle.trailer": VEHICLE,
    "vehicle.construction": VEHICLE,
    "human.pedestrian.adult": PERSON,
    "human.pedestrian.child": PERSON,
    "human.pedestrian.construction_worker": PERSON,
    "vehicle.motorcycle": CYCLE,
    "vehicle.bicycle": CYCLE,
    "movable_object.trafficcone": CONE,
    "movable_object.barrier": BARRIER,
}

LANES_FORWARD = (-1.6, -4.8)  # drive +x; the ego uses the first
LANES_BACKWARD = (1.6, 4.8)  # drive -x
BIKE_LANE = 6.7
PARKING = 8.6
SIDEWALK = (10.6, 13.6)
POLE_LINE = 10.5  # clear of the widest parked trailer (8.6 + 3.3 / 2)
WALL_LINE = 14.2
BUILDING_LINE = 15.0

EGO_SIZE = (1.9, 4.7, 1.8)
SAMPLE_STEP = 0.25  # seconds between collision checks of moving actors


# Parts of an actor, in fractions of its box: (rear, front) along the length from the rear face,
# (bottom, top) of the height, and the width; their union's tight box is the actor's box. They are
# what lets a detector tell front from back: a car's hood is lower than its cabin, which is set
# back; a truck's cab is lower than its cargo box; a trailer's box stands on wheels at the rear and
# on a low drawbar in front; a rider sits behind the middle of a cycle, whose handlebars stand
# above the saddle when it is parked. Buses, pedestrians, cones and barriers stay one block
# (near-symmetric in reality too).
Part = tuple[tuple[float, float], tuple[float, float], float]
_PARTS: dict[str, tuple[Part, ...]] = {
    "vehicle.car": (((0.0, 1.0), (0.0, 0.52), 1.0),  # body, hood and trunk lid
                    ((0.12, 0.62), (0.52, 1.0), 0.88)),  # cabin, nearer the rear
    "vehicle.truck": (((0.0, 0.72), (0.0, 1.0), 1.0),  # cargo box
                      ((0.72, 0.77), (0.0, 0.35), 0.8),  # chassis between box and cab
                      ((0.77, 1.0), (0.0, 0.72), 1.0)),  # cab, lower than the box
    "vehicle.trailer": (((0.0, 0.86), (0.3, 1.0), 1.0),  # box, above the wheels
                        ((0.04, 0.32), (0.0, 0.3), 0.9),  # axles and wheels at the rear
                        ((0.86, 1.0), (0.2, 0.3), 0.3)),  # drawbar and hitch at coupling height
    "vehicle.construction": (((0.0, 1.0), (0.0, 0.45), 1.0),  # chassis
                             ((0.08, 0.42), (0.45, 1.0), 0.75),  # cab, at the rear
                             ((0.7, 1.0), (0.3, 0.7), 0.9)),  # bucket in front
    "vehicle.bicycle": (((0.0, 1.0), (0.0, 0.5), 0.4),  # wheels and frame
                        ((0.15, 0.5), (0.5, 1.0), 1.0),  # rider, behind the middle
                        ((0.75, 0.85), (0.5, 0.75), 0.9)),  # handlebars
    "vehicle.motorcycle": (((0.0, 1.0), (0.0, 0.45), 0.6),
                           ((0.15, 0.5), (0.45, 1.0), 1.0),
                           ((0.72, 0.85), (0.45, 0.7), 1.0)),
}
# Parked cycles have no rider: the frame and the handlebars, which are then the top.
_PARTS_WITHOUT_RIDER: dict[str, tuple[Part, ...]] = {
    "vehicle.bicycle": (((0.0, 1.0), (0.0, 0.7), 0.4), ((0.75, 0.85), (0.7, 1.0), 1.0)),
    "vehicle.motorcycle": (((0.0, 1.0), (0.0, 0.65), 0.7), ((0.72, 0.85), (0.65, 1.0), 1.0)),
}
_ONE_BLOCK: tuple[Part, ...] = (((0.0, 1.0), (0.0, 1.0), 1.0),)


def part_fractions(category: str, parked: bool) -> tuple[Part, ...]:
    """The parts of an actor of this category, as fractions of its box (see ``_PARTS``)."""
    if parked and category in _PARTS_WITHOUT_RIDER:
        return _PARTS_WITHOUT_RIDER[category]
    return _PARTS.get(category, _ONE_BLOCK)


def part_boxes(box: np.ndarray, parts: tuple[Part, ...]) -> np.ndarray:
    """(P, 7) boxes of the parts of an actor whose box (x, y, z, w, l, h, yaw) heads along yaw."""
    x, y, z, w, l, h, yaw = box
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.empty((len(parts), 7))
    for i, ((rear, front), (bottom, top), width) in enumerate(parts):
        along = (0.5 * (rear + front) - 0.5) * l  # from the centre towards the front
        out[i] = (x + c * along, y + s * along, z - h / 2 + 0.5 * (bottom + top) * h,
                  w * width, l * (front - rear), h * (top - bottom), yaw)
    return out


@dataclass(frozen=True)
class Actor:
    """One annotated object with a piecewise-linear track in the street frame.

    ``times`` (n,) are seconds from the scene start; ``xy`` (n, 2) the box centre at those times;
    before the first and after the last waypoint the actor stands still. ``yaw`` is constant.
    """

    category: str
    size: tuple[float, float, float]  # w, l, h
    times: np.ndarray
    xy: np.ndarray
    yaw: float
    parked: bool  # parked (vehicles) / without rider (cycles); else moving or stopped
    sitting: bool = False

    def position(self, t: float) -> np.ndarray:
        return np.array([np.interp(t, self.times, self.xy[:, 0]), np.interp(t, self.times, self.xy[:, 1])])

    def velocity(self, t: float) -> np.ndarray:
        seg = np.searchsorted(self.times, t, side="right") - 1
        if seg < 0 or seg >= len(self.times) - 1:
            return np.zeros(2)
        dt = self.times[seg + 1] - self.times[seg]
        return (self.xy[seg + 1] - self.xy[seg]) / dt

    def box(self, t: float) -> np.ndarray:
        """(7,) box x, y, z centre, w, l, h, yaw in the street frame."""
        x, y = self.position(t)
        w, l, h = self.size
        return np.array([x, y, h / 2.0, w, l, h, self.yaw])

    def parts(self, t: float) -> np.ndarray:
        """(P, 7) boxes of the actor's parts at time t; their tight box is :meth:`box`."""
        return part_boxes(self.box(t), part_fractions(self.category, self.parked))

    @property
    def material(self) -> int:
        return _ACTOR_MATERIAL[self.category]


@dataclass(frozen=True)
class SceneLayout:
    """A scene: static boxes, actors and an ego driving at constant speed along lane -1.6."""

    duration: float
    ego_speed: float
    static_boxes: np.ndarray  # (S, 7) x, y, z, w, l, h, yaw
    static_material: np.ndarray  # (S,) int
    actors: tuple[Actor, ...]

    def ego_xy(self, t: float) -> np.ndarray:
        return np.array([self.ego_speed * t, LANES_FORWARD[0]])

    def actor_boxes(self, t: float) -> np.ndarray:
        """(A, 7) boxes of every actor at time t."""
        if not self.actors:
            return np.zeros((0, 7))
        return np.stack([a.box(t) for a in self.actors])

    def cast_boxes(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the LiDAR sees at time t: the boxes (K, 7) of every actor's parts, then the static
        structure; the actor each belongs to (K,), -1 for structure; and their materials (K,)."""
        parts = [a.parts(t) for a in self.actors]
        owner = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)]
                               + [np.full(len(self.static_boxes), -1)])
        material = np.concatenate([np.full(len(p), a.material) for a, p in zip(self.actors, parts, strict=True)]
                                  + [self.static_material])
        boxes = np.concatenate([*parts, self.static_boxes.reshape(-1, 7)])
        return boxes, owner.astype(np.int64), material.astype(np.int64)


def _stationary(category: str, size, x: float, y: float, yaw: float, parked: bool, **kw) -> Actor:
    return Actor(category, size, np.array([0.0]), np.array([[x, y]]), yaw, parked, **kw)


def _constant_velocity(category: str, size, x: float, y: float, v: float, yaw: float,
                       duration: float) -> Actor:
    """Moves along x at speed v (negative for -x) for the whole scene."""
    times = np.array([0.0, duration])
    xy = np.array([[x, y], [x + v * duration, y]])
    return Actor(category, size, times, xy, yaw, parked=False)


class _Placer:
    """Adds actors whose footprints never overlap an already placed one at any sampled time."""

    def __init__(self, duration: float, ego_speed: float) -> None:
        self.times = np.arange(0.0, duration + 1e-9, SAMPLE_STEP)
        self.boxes: list[np.ndarray] = []  # each (T, 4): x_lo, x_hi, y_lo, y_hi per time
        ego = Actor("ego", EGO_SIZE, np.array([0.0, duration]),
                    np.array([[0.0, LANES_FORWARD[0]], [ego_speed * duration, LANES_FORWARD[0]]]),
                    0.0, parked=False)
        self.actors: list[Actor] = []
        self._add(ego, keep=False)

    def _footprints(self, actor: Actor) -> np.ndarray:
        xs = np.interp(self.times, actor.times, actor.xy[:, 0])
        ys = np.interp(self.times, actor.times, actor.xy[:, 1])
        w, l, _ = actor.size
        c, s = abs(np.cos(actor.yaw)), abs(np.sin(actor.yaw))
        ex, ey = c * l / 2 + s * w / 2 + 0.25, s * l / 2 + c * w / 2 + 0.25  # 25 cm clearance
        return np.stack([xs - ex, xs + ex, ys - ey, ys + ey], axis=1)

    def _add(self, actor: Actor, keep: bool = True) -> None:
        self.boxes.append(self._footprints(actor))
        if keep:
            self.actors.append(actor)

    def try_add(self, actor: Actor) -> bool:
        fp = self._footprints(actor)
        if self.boxes:
            others = np.stack(self.boxes)  # (K, T, 4)
            overlap = (
                (fp[None, :, 0] < others[:, :, 1]) & (others[:, :, 0] < fp[None, :, 1])
                & (fp[None, :, 2] < others[:, :, 3]) & (others[:, :, 2] < fp[None, :, 3])
            )
            if overlap.any():
                return False
        self._add(actor)
        return True


def _jitter_size(rng: np.random.Generator, category: str) -> tuple[float, float, float]:
    w, l, h = CATEGORY_SIZES[category]
    f = rng.normal(1.0, 0.06, size=3).clip(0.85, 1.15)
    return (round(w * f[0], 3), round(l * f[1], 3), round(h * f[2], 3))


def _pick(rng: np.random.Generator, options: dict[str, float]) -> str:
    names = list(options)
    p = np.array([options[n] for n in names])
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _cross_streets(rng: np.random.Generator, x_lo: float, x_hi: float) -> list[tuple[float, float]]:
    """(x_start, x_end) of the side streets crossing the street, a block apart."""
    streets = []
    x = x_lo + rng.uniform(20, 120)
    while x < x_hi:
        width = rng.uniform(12, 20)
        streets.append((x, x + width))
        x += width + rng.uniform(70, 150)
    return streets


def _building_row(rng: np.random.Generator, lo: float, hi: float, front: float, side: float,
                  heights: tuple[float, float], along_x: bool, gaps: list[tuple[float, float]],
                  setback: tuple[float, float] = (0.0, 3.0)) -> list[list[float]]:
    """Buildings from lo to hi along x (or along y), their fronts on the line ``front`` facing
    the street on ``side``, with alleys between some, none inside ``gaps``."""
    boxes = []
    u = lo - rng.uniform(0, 20)
    while u < hi:
        length = rng.uniform(10, 40)
        depth = rng.uniform(10, 20)
        height = rng.uniform(*heights)
        centre = front + side * (rng.uniform(*setback) + depth / 2)
        a, b = u, u + length
        for g0, g1 in gaps:  # cut back to the corner of a side street
            if a < g1 and g0 < b:
                a, b = (a, g0) if a < g0 else (g1, b)
        if b - a > 2.0:
            if along_x:
                boxes.append([(a + b) / 2, centre, height / 2, depth, b - a, height, 0.0])
            else:
                boxes.append([centre, (a + b) / 2, height / 2, b - a, depth, height, 0.0])
        u += length + (rng.uniform(2, 8) if rng.random() < 0.5 else 0.3)
    return boxes


def _static_structure(rng: np.random.Generator, x_lo: float, x_hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Buildings along the street with side streets between blocks, a taller row behind them,
    the buildings lining the side streets, walls and fences, poles. The far field, what a real
    sensor sees down the side streets and over low buildings, is what the rows behind give."""
    boxes, materials = [], []
    streets = _cross_streets(rng, x_lo, x_hi)
    for side in (-1.0, 1.0):
        front = _building_row(rng, x_lo, x_hi, side * BUILDING_LINE, side, (6, 30), True, streets, (0.0, 10.0))
        behind = _building_row(rng, x_lo, x_hi, side * (BUILDING_LINE + rng.uniform(30, 45)), side,
                               (10, 45), True, [])
        boxes += front + behind
        materials += [BUILDING] * (len(front) + len(behind))
        for x0, x1 in streets:  # the side street's own buildings, to 90 m from the street
            for edge, facing in ((x0, -1.0), (x1, 1.0)):
                row = _building_row(rng, BUILDING_LINE + 20, 90.0, edge, facing, (6, 30), False, [])
                for box in row:
                    box[1] *= side
                boxes += row
                materials += [BUILDING] * len(row)
        x = x_lo - rng.uniform(0, 10)
        while x < x_hi:  # low walls and fences in front of some buildings
            length = rng.uniform(4, 15)
            if rng.random() < 0.4 and not any(x < g1 and g0 < x + length for g0, g1 in streets):
                height = rng.uniform(0.8, 2.5)
                boxes.append([x + length / 2, side * WALL_LINE, height / 2, 0.3, length, height, 0.0])
                materials.append(WALL)
            x += length + rng.uniform(2, 12)
        x = x_lo + rng.uniform(0, 15)
        while x < x_hi:  # poles and tree trunks
            boxes.append([x, side * POLE_LINE, 2.5, 0.3, 0.3, 5.0, 0.0])
            materials.append(POLE)
            x += rng.uniform(10, 25)
    return np.asarray(boxes, dtype=np.float64), np.asarray(materials, dtype=np.int64)


def _work_zone(rng: np.random.Generator, placer: _Placer, x0: float, duration: float) -> tuple[float, float]:
    """Cones along the right bike lane, barriers and a construction vehicle in the parking strip."""
    length = rng.uniform(25, 40)
    x1 = x0 + length
    for x in np.arange(x0, x1, rng.uniform(2.5, 4.0)):
        placer.try_add(_stationary("movable_object.trafficcone", _jitter_size(rng, "movable_object.trafficcone"),
                                   x, -BIKE_LANE + rng.normal(0, 0.05), rng.uniform(-np.pi, np.pi), False))
    cv = "vehicle.construction"
    placer.try_add(_stationary(cv, _jitter_size(rng, cv), x0 + length * 0.6, -PARKING - 0.3, 0.0, True))
    x = x0 + 1.0
    while x < x0 + length * 0.4:  # barriers in a row, their long side along the street
        placer.try_add(_stationary("movable_object.barrier", _jitter_size(rng, "movable_object.barrier"),
                                   x, -PARKING + 0.4, np.pi / 2 + rng.normal(0, 0.03), False))
        x += 3.2
    for _ in range(rng.integers(1, 4)):  # workers standing or walking slowly in the zone
        cat = "human.pedestrian.construction_worker"
        xw = rng.uniform(x0, x1)
        if rng.random() < 0.5:
            actor = _stationary(cat, _jitter_size(rng, cat), xw, -PARKING - 0.8, rng.uniform(-np.pi, np.pi), False)
        else:
            v = rng.uniform(0.3, 0.8) * rng.choice([-1, 1])
            actor = Actor(cat, _jitter_size(rng, cat), np.array([0.0, duration]),
                          np.array([[xw, -PARKING - 1.0], [xw + v * duration, -PARKING - 1.0]]),
                          0.0 if v > 0 else np.pi, parked=False)
        placer.try_add(actor)
    return x0, x1


def _parked(rng: np.random.Generator, placer: _Placer, side: float, x_lo: float, x_hi: float,
            skip: tuple[float, float] | None) -> None:
    """Vehicles and cycles parked along one curb, end to end with gaps."""
    x = x_lo + rng.uniform(0, 8)
    while x < x_hi:
        cat = _pick(rng, {"vehicle.car": 0.68, "vehicle.truck": 0.12, "vehicle.trailer": 0.05,
                          "vehicle.bicycle": 0.08, "vehicle.motorcycle": 0.07})
        size = _jitter_size(rng, cat)
        if rng.random() < 0.3 or (skip and skip[0] - 15 < x < skip[1] + 2):
            x += rng.uniform(3, 12)
            continue
        yaw = (0.0 if side < 0 else np.pi) + rng.normal(0, 0.03)
        y = side * (PARKING + rng.normal(0, 0.1))
        if cat in ("vehicle.bicycle", "vehicle.motorcycle"):
            y = side * (PARKING + 0.6)
            size = (size[0], size[1], size[2] * 0.85)  # no rider
        placer.try_add(_stationary(cat, size, x + size[1] / 2, y, yaw, True))
        x += size[1] + rng.uniform(0.8, 4.0)


def _traffic(rng: np.random.Generator, placer: _Placer, lane_y: float, speed: float,
             x_lo: float, x_hi: float, duration: float, gap: tuple[float, float]) -> None:
    """Vehicles along one lane at one speed (negative: driving -x), kept apart by the gap."""
    direction = 1.0 if lane_y < 0 else -1.0
    span = abs(speed) * duration
    lo, hi = (x_lo - span, x_hi) if direction > 0 else (x_lo, x_hi + span)
    x = lo + rng.uniform(0, gap[1])
    while x < hi:
        cat = _pick(rng, {"vehicle.car": 0.78, "vehicle.truck": 0.08, "vehicle.bus.rigid": 0.08,
                          "vehicle.bus.bendy": 0.02, "vehicle.motorcycle": 0.04})
        size = _jitter_size(rng, cat)
        yaw = 0.0 if direction > 0 else np.pi
        y = lane_y + rng.normal(0, 0.15)
        if speed == 0.0:
            actor = _stationary(cat, size, x + size[1] / 2, y, yaw, parked=False)
        else:
            actor = _constant_velocity(cat, size, x + size[1] / 2, y, direction * speed, yaw, duration)
        placer.try_add(actor)
        x += size[1] + rng.uniform(*gap)


def _cyclists(rng: np.random.Generator, placer: _Placer, x_lo: float, x_hi: float, duration: float) -> None:
    for side in (-1.0, 1.0):
        for _ in range(max(1, int((x_hi - x_lo) / 60))):
            cat = "vehicle.bicycle" if rng.random() < 0.7 else "vehicle.motorcycle"
            w, l, h = _jitter_size(rng, cat)
            size = (w, l, h * 1.3)  # with rider
            v = rng.uniform(3, 6) if cat == "vehicle.bicycle" else rng.uniform(5, 9)
            direction = 1.0 if side < 0 else -1.0
            x = rng.uniform(x_lo, x_hi) - direction * v * duration / 2
            placer.try_add(_constant_velocity(cat, size, x, side * BIKE_LANE, direction * v,
                                              0.0 if direction > 0 else np.pi, duration))


def _pedestrians(rng: np.random.Generator, placer: _Placer, x_lo: float, x_hi: float, duration: float) -> None:
    for side in (-1.0, 1.0):
        for _ in range(int((x_hi - x_lo) / 6)):  # on the sidewalk: walking, standing, sitting
            cat = "human.pedestrian.child" if rng.random() < 0.1 else "human.pedestrian.adult"
            size = _jitter_size(rng, cat)
            x = rng.uniform(x_lo, x_hi)
            y = side * rng.uniform(*SIDEWALK)
            kind = rng.random()
            if kind < 0.6:
                v = rng.uniform(0.9, 1.6) * rng.choice([-1, 1])
                actor = Actor(cat, size, np.array([0.0, duration]),
                              np.array([[x, y], [x + v * duration, y]]), 0.0 if v > 0 else np.pi, False)
            elif kind < 0.9:
                actor = _stationary(cat, size, x, y, rng.uniform(-np.pi, np.pi), False)
            else:
                size = (size[0], size[1] * 1.3, size[2] * 0.7)
                actor = _stationary(cat, size, x, side * (SIDEWALK[1] - 0.3), rng.uniform(-np.pi, np.pi),
                                    False, sitting=True)
            placer.try_add(actor)
    crossing = rng.uniform(x_lo + 20, x_hi - 20) if x_hi - x_lo > 60 else (x_lo + x_hi) / 2
    for _ in range(6):  # crossing at a crosswalk: wait at the kerb, walk across, stand
        cat = "human.pedestrian.adult"
        size = _jitter_size(rng, cat)
        side = rng.choice([-1.0, 1.0])
        x = crossing + rng.uniform(-2, 2)
        t0 = rng.uniform(0, max(duration - 4, 0.5))
        v = rng.uniform(1.1, 1.5)
        y0, y1 = side * 10.4, -side * 10.4
        t1 = t0 + abs(y1 - y0) / v
        actor = Actor(cat, size, np.array([t0, t1]), np.array([[x, y0], [x, y1]]), -side * np.pi / 2, False)
        placer.try_add(actor)


def build_scene(rng: np.random.Generator, duration: float) -> SceneLayout:
    """Draw one scene; every detection class occurs near the start of the ego's route."""
    ego_speed = float(rng.uniform(3.0, 9.0))
    route = ego_speed * duration
    x_lo, x_hi = -70.0, route + 70.0
    placer = _Placer(duration, ego_speed)
    zone = _work_zone(rng, placer, rng.uniform(8, 16), duration)
    # a bus coming the other way close to the start, then the rest of the traffic
    bus = "vehicle.bus.rigid"
    placer.try_add(_constant_velocity(bus, _jitter_size(rng, bus), rng.uniform(30, 50), LANES_BACKWARD[1],
                                      -rng.uniform(3, 6), np.pi, duration))
    for lane in (*LANES_FORWARD, *LANES_BACKWARD):
        if lane == LANES_FORWARD[0]:  # the ego's lane moves with the ego, cars ahead and behind
            speed, gap = ego_speed, (12.0, 30.0)
        elif lane == LANES_FORWARD[1] and rng.random() < 0.3:
            speed, gap = 0.0, (1.5, 3.0)  # a queue of stopped vehicles
        else:
            speed, gap = float(rng.uniform(4, 13)), (8.0, 30.0)
        _traffic(rng, placer, lane, speed, x_lo, x_hi, duration, gap)
    _parked(rng, placer, -1.0, x_lo, x_hi, skip=zone)
    _parked(rng, placer, 1.0, x_lo, x_hi, skip=None)
    _cyclists(rng, placer, x_lo, x_hi, duration)
    _pedestrians(rng, placer, x_lo + 40, x_hi - 40, duration)
    _ensure_classes(rng, placer, duration)
    static, material = _static_structure(rng, x_lo - 60, x_hi + 60)
    return SceneLayout(duration, ego_speed, static, material, tuple(placer.actors))


_CLASS_OF_CATEGORY = {
    "vehicle.car": "car", "vehicle.truck": "truck", "vehicle.bus.rigid": "bus",
    "vehicle.bus.bendy": "bus", "vehicle.trailer": "trailer",
    "vehicle.construction": "construction_vehicle", "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian", "human.pedestrian.construction_worker": "pedestrian",
    "vehicle.motorcycle": "motorcycle", "vehicle.bicycle": "bicycle",
    "movable_object.trafficcone": "traffic_cone", "movable_object.barrier": "barrier",
}


def detection_class(category: str) -> str:
    return _CLASS_OF_CATEGORY[category]


def _ensure_classes(rng: np.random.Generator, placer: _Placer, duration: float) -> None:
    """Parks one object of each class missing within 35 m ahead of the start on the left curb."""
    present = {detection_class(a.category) for a in placer.actors if -10 < a.position(0.0)[0] < 35}
    fallback = {"car": "vehicle.car", "truck": "vehicle.truck", "bus": "vehicle.bus.rigid",
                "trailer": "vehicle.trailer", "construction_vehicle": "vehicle.construction",
                "pedestrian": "human.pedestrian.adult", "motorcycle": "vehicle.motorcycle",
                "bicycle": "vehicle.bicycle", "traffic_cone": "movable_object.trafficcone",
                "barrier": "movable_object.barrier"}
    for cls in DETECTION_CLASSES:
        if cls in present:
            continue
        cat = fallback[cls]
        size = _jitter_size(rng, cat)
        y = SIDEWALK[0] + 0.5 if cls == "pedestrian" else PARKING
        for x in np.arange(4.0, 60.0, 1.5):  # first free spot on the left
            if placer.try_add(_stationary(cat, size, x, y, np.pi, True)):
                break
