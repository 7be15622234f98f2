"""Scene layout of the synthetic street world: static structure, actors and the ego route.

Everything here is in the *street frame*: x along the street (the ego drives towards +x),
y across it (right-hand traffic: the ego's lanes are at negative y), z up, ground at z = 0.
The writer maps the street frame to the global frame with one rotation and offset per scene.

Cross-section of the street (y in metres)::

    +15 ..        buildings                 -15 ..  buildings
    +14.2         walls / fences            -14.2   walls / fences
    +10 .. +14    sidewalk, poles at +10.2  -10 .. -14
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
POLE_LINE = 10.2
WALL_LINE = 14.2
BUILDING_LINE = 15.0

EGO_SIZE = (1.9, 4.7, 1.8)
SAMPLE_STEP = 0.25  # seconds between collision checks of moving actors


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


def _static_structure(rng: np.random.Generator, x_lo: float, x_hi: float) -> tuple[np.ndarray, np.ndarray]:
    boxes, materials = [], []
    for side in (-1.0, 1.0):
        x = x_lo - rng.uniform(0, 20)
        while x < x_hi:  # buildings with alleys between them
            length = rng.uniform(10, 40)
            depth = rng.uniform(10, 20)
            height = rng.uniform(6, 30)
            setback = rng.uniform(0, 3)
            y = side * (BUILDING_LINE + setback + depth / 2)
            boxes.append([x + length / 2, y, height / 2, depth, length, height, 0.0])
            materials.append(BUILDING)
            x += length + (rng.uniform(2, 8) if rng.random() < 0.5 else 0.3)
        x = x_lo - rng.uniform(0, 10)
        while x < x_hi:  # low walls and fences in front of some buildings
            length = rng.uniform(4, 15)
            if rng.random() < 0.4:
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
    static, material = _static_structure(rng, x_lo - 30, x_hi + 30)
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
