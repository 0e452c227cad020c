"""Scene layout and ego trajectory of the synthetic world (its ray caster: ``synth.raycast``).

Everything is analytic: ground plane z = 0, oriented boxes (buildings, parked and moving vehicles, pedestrians,
barriers and the other detection classes) with constant velocity, and a sky at infinity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from visionpad.synth import street_map as sm

# Object kinds; categories are real nuScenes names (sample_annotation.category_name).
KIND_BUILDING, KIND_VEHICLE, KIND_PEDESTRIAN, KIND_BARRIER = 0, 1, 2, 3
# the other nuScenes detection classes (``all_classes`` worlds only)
KIND_TRUCK, KIND_BUS, KIND_TRAILER, KIND_CONSTRUCTION, KIND_BICYCLE, KIND_MOTORCYCLE, KIND_CONE = 4, 5, 6, 7, 8, 9, 10
KIND_CATEGORY = {
    KIND_BUILDING: None,  # static structure: not annotated, as in nuScenes
    KIND_VEHICLE: "vehicle.car",
    KIND_PEDESTRIAN: "human.pedestrian.adult",
    KIND_BARRIER: "movable_object.barrier",
    KIND_TRUCK: "vehicle.truck",
    KIND_BUS: "vehicle.bus.rigid",
    KIND_TRAILER: "vehicle.trailer",
    KIND_CONSTRUCTION: "vehicle.construction",
    KIND_BICYCLE: "vehicle.bicycle",
    KIND_MOTORCYCLE: "vehicle.motorcycle",
    KIND_CONE: "movable_object.trafficcone",
}
VEHICLE_KINDS = (KIND_VEHICLE, KIND_TRUCK, KIND_BUS, KIND_TRAILER, KIND_CONSTRUCTION)  # vehicle.* attributes
CYCLE_KINDS = (KIND_BICYCLE, KIND_MOTORCYCLE)                                          # cycle.* attributes
# Mean (w, l, h) of each class's annotations in nuScenes trainval (the sizes mmdetection3d's anchors use),
# and the half-range of the uniform jitter applied per object.
CLASS_WLH = {KIND_TRUCK: (2.51, 6.93, 2.84), KIND_BUS: (2.94, 10.5, 3.47), KIND_TRAILER: (2.90, 10.2, 3.87),
             KIND_CONSTRUCTION: (2.73, 6.37, 3.19), KIND_BICYCLE: (0.60, 1.70, 1.28),
             KIND_MOTORCYCLE: (0.77, 2.11, 1.47), KIND_CONE: (0.41, 0.41, 1.07)}
SIZE_JITTER = 0.1
# Occupancy labels written to the ground truth.
LABEL_FREE, LABEL_GROUND, LABEL_STRUCTURE, LABEL_VEHICLE, LABEL_PEDESTRIAN, LABEL_BARRIER = range(6)
KIND_LABEL = {KIND_BUILDING: LABEL_STRUCTURE, KIND_VEHICLE: LABEL_VEHICLE,
              KIND_PEDESTRIAN: LABEL_PEDESTRIAN, KIND_BARRIER: LABEL_BARRIER,
              **{k: LABEL_VEHICLE for k in (KIND_TRUCK, KIND_BUS, KIND_TRAILER, KIND_CONSTRUCTION, KIND_BICYCLE,
                                            KIND_MOTORCYCLE)}, KIND_CONE: LABEL_BARRIER}

HIT_SKY, HIT_GROUND = -2, -1
LANE_OFFSET_M = sm.LANE_WIDTH_M  # lateral offset of the traffic lanes from the ego path
CROSS_HALF_WIDTH_M = sm.CROSS_HALF_WIDTH_M    # half width of the side street kept free of buildings and parked cars
CROSS_LANE_OFFSET_M = sm.CROSS_LANE_OFFSET_M  # lanes of the side street, either side of its centre line
SIDE_STREET_STREAM = 104729  # the random stream of a side street without crossing traffic (its own: the rest stays)


@dataclass
class Scene:
    """One scene's world state, in the global frame at scene time t = 0 (seconds)."""

    speed: float            # ego speed, m/s
    yaw_rate: float         # ego yaw rate, rad/s
    start_xy: np.ndarray    # [2]
    start_yaw: float
    center0: np.ndarray     # [M, 3] box centres at t = 0
    size_wlh: np.ndarray    # [M, 3] nuScenes order (width, length, height)
    yaw: np.ndarray         # [M]
    velocity: np.ndarray    # [M, 3] m/s, constant
    kind: np.ndarray        # [M] int
    color: np.ndarray       # [M, 3] RGB in [0, 1]
    seed: int
    ground_seed: int
    layout: sm.StreetLayout | None = None  # the street map (synth.street_map): painted ground, map JSON, Occ3D
                                           # ground; None = open terrain

    def ego_pose(self, t: float) -> tuple[np.ndarray, float]:
        """Ego (x, y) and yaw at scene time t (unicycle, constant speed and yaw rate)."""
        yaw = self.start_yaw + self.yaw_rate * t
        if abs(self.yaw_rate) < 1e-9:
            xy = self.start_xy + self.speed * t * np.array([np.cos(self.start_yaw), np.sin(self.start_yaw)])
        else:
            r = self.speed / self.yaw_rate
            xy = self.start_xy + r * np.array([np.sin(yaw) - np.sin(self.start_yaw),
                                               -np.cos(yaw) + np.cos(self.start_yaw)])
        return xy, yaw

    def centers(self, t: float) -> np.ndarray:  # [M, 3]
        return self.center0 + self.velocity * t


class _Street:
    """The objects of one scene as they are placed along the ego's path (road frame: arc length ``s``, lateral
    offset to the left), and the side street they keep out of."""

    def __init__(self, speed, start_xy, start_yaw, tmp: Scene, cross_s: float | None):
        self.speed, self.start_xy, self.start_yaw, self.tmp, self.cross_s = speed, start_xy, start_yaw, tmp, cross_s
        self.centers, self.sizes, self.yaws, self.vels, self.kinds, self.colors = [], [], [], [], [], []

    def frame_at(self, s: float):
        """Road frame at arc length s: position, tangent, left normal, yaw."""
        t = s / max(self.speed, 1e-6)
        xy, yaw = self.tmp.ego_pose(t) if self.speed > 0 else (self.start_xy, self.start_yaw)
        tan = np.array([np.cos(yaw), np.sin(yaw)])
        return xy, tan, np.array([-tan[1], tan[0]]), yaw

    def in_street(self, a: float, b: float) -> bool:
        c = self.cross_s
        return c is not None and a < c + CROSS_HALF_WIDTH_M and b > c - CROSS_HALF_WIDTH_M

    def add(self, s, lateral, wlh, kind, color, yaw_off=0.0, vel_along=0.0, vel_across=0.0):
        xy, tan, nrm, yaw = self.frame_at(s)
        p = xy + lateral * nrm
        self.centers.append([p[0], p[1], wlh[2] / 2.0])
        self.sizes.append(wlh)
        self.yaws.append(yaw + yaw_off)
        v = vel_along * tan + vel_across * nrm
        self.vels.append([v[0], v[1], 0.0])
        self.kinds.append(kind)
        self.colors.append(color)


def _roadside(rng, st: _Street, side: int, s_lo: float, s_hi: float, cross_traffic: int) -> None:
    """Buildings, parked cars, pedestrians and barriers on one side (-1 right, 1 left) of the road."""
    s = s_lo
    while s < s_hi:  # buildings
        ln = rng.uniform(8.0, 16.0)
        depth = rng.uniform(6.0, 12.0)
        h = rng.uniform(5.0, 16.0)
        lat = side * (rng.uniform(12.0, 16.0) + depth / 2)
        if not cross_traffic or not st.in_street(s, s + ln):  # the draws as for parked cars (below)
            color = rng.uniform(0.35, 0.85, 3)
            if not st.in_street(s, s + ln):
                st.add(s + ln / 2, lat, [depth, ln, h], KIND_BUILDING, color)
        s += ln + rng.uniform(1.0, 5.0)
    s = s_lo
    while s < s_hi:  # parked cars
        # a crossing-traffic world skips the draws of a car its side street removes; a side street alone removes
        # the car after its draws, so the rest of the world stays as without it
        if rng.random() < 0.6 and (not cross_traffic or not st.in_street(s - 2.5, s + 2.5)):
            lat = side * rng.uniform(5.6, 6.4)
            wlh = [rng.uniform(1.7, 2.0), rng.uniform(3.9, 4.8), rng.uniform(1.4, 1.7)]
            color, yaw_off = rng.uniform(0.05, 0.95, 3), rng.uniform(-0.05, 0.05)
            if not st.in_street(s - 2.5, s + 2.5):
                st.add(s, lat, wlh, KIND_VEHICLE, color, yaw_off=yaw_off)
        s += rng.uniform(6.0, 12.0)
    for _ in range(int(rng.integers(2, 5))):  # pedestrians on the sidewalk
        walk = rng.choice([0.0, 1.2, -1.2])
        st.add(rng.uniform(s_lo, s_hi), side * rng.uniform(8.0, 9.5), [0.6, 0.6, rng.uniform(1.6, 1.85)],
               KIND_PEDESTRIAN, rng.uniform(0.1, 0.9, 3), vel_along=walk)
    for _ in range(int(rng.integers(1, 3))):  # barriers on the kerb, beyond the parked cars
        s, lat = rng.uniform(s_lo, s_hi), side * rng.uniform(7.6, 7.9)
        if not st.in_street(s - 1.0, s + 1.0):
            st.add(s, lat, [0.5, 2.0, 1.0], KIND_BARRIER, np.array([0.9, 0.5, 0.1]))


def _traffic(rng, st: _Street, s_lo: float, s_hi: float, cross_traffic: int, duration_s: float) -> None:
    """Traffic at constant velocity in the neighbouring lanes (the ego drives on the path itself, so no vehicle
    ever overlaps it): same direction on the right, oncoming on the left; then ``cross_traffic`` cars on two lanes
    of the side street, each seen crossing during the scene (they do not yield to the lane traffic, so two boxes
    may briefly interpenetrate: the ray caster shows the nearest surface)."""
    for _ in range(int(rng.integers(3, 7))):
        same = rng.random() < 0.5
        v = st.speed + rng.uniform(-2.5, 3.0) if same else -rng.uniform(4.0, 9.0)
        st.add(rng.uniform(s_lo + 10, s_hi), LANE_OFFSET_M * (-1 if same else 1),
               [rng.uniform(1.8, 2.0), rng.uniform(4.0, 4.8), rng.uniform(1.45, 1.75)],
               KIND_VEHICLE, rng.uniform(0.05, 0.95, 3), vel_along=v)
    for i in range(cross_traffic):
        lane = 1 if i % 2 == 0 else -1
        v = lane * rng.uniform(4.0, 9.0)
        lat0 = -v * duration_s / 2 + rng.uniform(-8.0, 8.0) - 12.0 * (i // 2) * np.sign(v)
        st.add(st.cross_s + lane * CROSS_LANE_OFFSET_M, lat0,
               [rng.uniform(1.8, 2.0), rng.uniform(4.0, 4.8), rng.uniform(1.45, 1.75)],
               KIND_VEHICLE, rng.uniform(0.05, 0.95, 3), yaw_off=np.pi / 2, vel_across=v)


def _other_classes(st: _Street, seed: int, s_lo: float, s_hi: float) -> None:
    """The other detection classes (:func:`_add_detection_classes`), from a random stream of their own, on free
    ground; an object the side street keeps out still takes its footprint, so the rest is placed as without it."""
    withheld = []

    def footprint(s, lateral, wlh, yaw_off):
        xy, _, nrm, yaw = st.frame_at(s)
        return _rectangle(xy + lateral * nrm, wlh, yaw + yaw_off)

    def fits(s, lateral, wlh, yaw_off):
        mine = footprint(s, lateral, wlh, yaw_off)
        return not any(footprints_overlap(mine, _rectangle(np.asarray(c[:2]), w, y))
                       for c, w, y in zip(st.centers, st.sizes, st.yaws)) and \
            not any(footprints_overlap(mine, r) for r in withheld)

    def place(s, lateral, wlh, kind, color, yaw_off=0.0, vel_along=0.0):
        if abs(lateral) > sm.ROAD_HALF_WIDTH_M and st.in_street(s - wlh[1] / 2, s + wlh[1] / 2):
            withheld.append(footprint(s, lateral, wlh, yaw_off))  # beside the road, but in the side street
        else:
            st.add(s, lateral, wlh, kind, color, yaw_off=yaw_off, vel_along=vel_along)

    _add_detection_classes(np.random.default_rng([seed, 7919]), place, fits, s_lo, s_hi, st.speed)


def make_scene(rng: np.random.Generator, duration_s: float, seed: int, cross_traffic: int = 0,
               all_classes: bool = False, side_street: bool = False, start_xy=None) -> Scene:
    """Lay out a street: buildings, parked cars, traffic in both lanes, pedestrians, barriers, and
    ``cross_traffic`` vehicles on a side street that crosses ahead of the ego's path.

    Traffic in the lanes moves parallel to the ego, and for such motion a static-world reprojection
    is satisfied exactly by a wrongly scaled depth (s = v_ego / (v_ego - v_obj)), so no monocular
    temporal loss can see it; crossing traffic moves across the epipolar lines and can be seen.
    Each option draws from what it adds only: ``cross_traffic=0`` and ``all_classes=False`` leave the main random
    stream as it is. ``all_classes`` adds the other nuScenes detection classes (see :func:`_add_detection_classes`)
    from a random stream of their own. ``side_street`` (without crossing traffic) puts a side street anywhere from a
    quarter of the ego's path to 14 m beyond it, from a stream of its own. ``start_xy`` places the scene (the writer
    gives the scenes of one map disjoint cells); the draw it replaces is kept, so the rest of the world does not
    move in its own frame. Objects beside the road keep out of a side street (buildings, parked cars, barriers, and
    with ``all_classes`` the parked row, cycles and cones)."""
    speed = float(rng.uniform(3.0, 8.0))
    yaw_rate = float(rng.uniform(-0.01, 0.01))
    drawn_xy = rng.uniform(300.0, 1500.0, size=2)
    start_xy = drawn_xy if start_xy is None else np.asarray(start_xy, float)
    start_yaw = float(rng.uniform(-np.pi, np.pi))
    tmp = Scene(speed, yaw_rate, start_xy, start_yaw, *([np.zeros((0, 3))] * 2), np.zeros(0),
                np.zeros((0, 3)), np.zeros(0, int), np.zeros((0, 3)), seed, seed)
    length = speed * duration_s
    s_lo, s_hi = -40.0, length + 70.0
    # the side street: beyond the ego's last position (so no crossing vehicle ever meets the ego)
    # and within ~20 m of it (inside the cpu-tiny grid); buildings and parked cars leave it free
    cross_s = length + float(rng.uniform(6.0, 14.0)) if cross_traffic else None
    if cross_s is None and side_street:
        cross_s = float(np.random.default_rng([seed, SIDE_STREET_STREAM]).uniform(0.25 * length, length + 14.0))
    st = _Street(speed, start_xy, start_yaw, tmp, cross_s)
    for side in (-1, 1):
        _roadside(rng, st, side, s_lo, s_hi, cross_traffic)
    _traffic(rng, st, s_lo, s_hi, cross_traffic, duration_s)
    if all_classes:
        _other_classes(st, seed, s_lo, s_hi)
    layout = sm.street_layout(sm.RoadFrame.of_path(start_xy, start_yaw, speed, yaw_rate), -sm.MAP_BEHIND_M,
                              length + sm.MAP_AHEAD_M, cross_s)
    return Scene(speed, yaw_rate, start_xy, start_yaw, np.array(st.centers, float), np.array(st.sizes, float),
                 np.array(st.yaws, float), np.array(st.vels, float), np.array(st.kinds, int),
                 np.array(st.colors, float), seed, seed + 17, layout)


def _jittered(rng, kind):
    return [float(x) * rng.uniform(1 - SIZE_JITTER, 1 + SIZE_JITTER) for x in CLASS_WLH[kind]]


def _rectangle(xy, wlh, yaw):  # footprint corners [4, 2]
    c, si = np.cos(yaw), np.sin(yaw)
    ax = np.array([[c, si], [-si, c]])  # length axis, width axis
    h = np.array([wlh[1], wlh[0]]) / 2
    return np.array([xy + sx * h[0] * ax[0] + sy * h[1] * ax[1] for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1))])


def footprints_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex footprints [4, 2] (rectangles)."""
    for poly in (a, b):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _add_detection_classes(rng, add, fits, s_lo, s_hi, speed):
    """Trucks, buses, trailers, construction vehicles, bicycles, motorcycles and traffic cones at
    nuScenes-like sizes and roughly nuScenes' relative frequencies (cars stay the commonest class,
    then pedestrians, barriers and cones, trucks; buses, trailers, construction vehicles and cycles
    are rarer). Large vehicles park in a row beyond the sidewalk, cycles ride or stand on the
    sidewalk, cones line the kerb, trucks and buses also drive in the right-hand lane. An object is
    placed only where its footprint overlaps no earlier box (``fits``)."""
    for side in (-1, 1):
        s = s_lo
        while s < s_hi:  # a row of large parked vehicles between the sidewalk and the buildings
            kind = rng.choice([KIND_TRUCK, KIND_TRAILER, KIND_CONSTRUCTION, KIND_BUS], p=[0.5, 0.2, 0.2, 0.1])
            wlh = _jittered(rng, kind)
            lat, yaw_off = side * rng.uniform(10.4, 10.8), rng.uniform(-0.03, 0.03)
            if rng.random() < 0.6 and fits(s + wlh[1] / 2, lat, wlh, yaw_off):
                add(s + wlh[1] / 2, lat, wlh, kind, rng.uniform(0.1, 0.9, 3), yaw_off=yaw_off)
            s += wlh[1] + rng.uniform(3.0, 10.0)
        for _ in range(int(rng.integers(2, 5))):  # cycles on the sidewalk, riding or standing
            kind = KIND_BICYCLE if rng.random() < 0.5 else KIND_MOTORCYCLE
            wlh, s_pos, lat = _jittered(rng, kind), rng.uniform(s_lo, s_hi), side * rng.uniform(8.4, 9.2)
            v = float(rng.choice([0.0, 3.0, -3.0]))
            yaw_off = np.pi if v < 0 else 0.0
            if fits(s_pos, lat, wlh, yaw_off):
                add(s_pos, lat, wlh, kind, rng.uniform(0.1, 0.9, 3), vel_along=v, yaw_off=yaw_off)
        for _ in range(int(rng.integers(2, 4))):  # a short row of cones on the kerb
            s0 = rng.uniform(s_lo, s_hi)
            for k in range(int(rng.integers(3, 6))):
                wlh, lat = _jittered(rng, KIND_CONE), side * rng.uniform(7.0, 7.3)
                if fits(s0 + 1.2 * k, lat, wlh, 0.0):
                    add(s0 + 1.2 * k, lat, wlh, KIND_CONE, np.array([0.95, 0.45, 0.05]))
    for _ in range(int(rng.integers(1, 4))):  # trucks and buses driving in the right-hand lane
        kind = KIND_TRUCK if rng.random() < 0.7 else KIND_BUS
        wlh, s_pos = _jittered(rng, kind), rng.uniform(s_lo + 10, s_hi)
        # a lane vehicle may still catch up with a car of the lane (the ray caster shows the nearest surface)
        if fits(s_pos, -LANE_OFFSET_M, wlh, 0.0):
            add(s_pos, -LANE_OFFSET_M, wlh, kind, rng.uniform(0.1, 0.9, 3), vel_along=speed + rng.uniform(-1.0, 1.0))
