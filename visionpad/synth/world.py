"""Scene layout, ego trajectory and an exact numpy ray caster for the synthetic world.

Everything is analytic: ground plane z = 0, oriented boxes (buildings, parked and moving
vehicles, pedestrians, barriers) with constant velocity, and a sky at infinity. The ray caster
returns the colour, the camera-z depth, the world velocity and the object id of every ray, so
images, lidar and ground truth come from one consistent model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from visionpad.synth import street_map as sm
from visionpad.synth.texture import fbm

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
SUN = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
AMBIENT = 0.45
# Rays are cast with d = R @ K^-1 [u, v, 1], whose camera z is 1, so the ray parameter is the
# camera-z depth. Slabs divide by direction components; this keeps them finite.
_DIR_EPS = 1e-12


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


def make_scene(rng: np.random.Generator, duration_s: float, seed: int, cross_traffic: int = 0,
               all_classes: bool = False, side_street: bool = False, start_xy=None) -> Scene:
    """Lay out a street: buildings, parked cars, traffic in both lanes, pedestrians, barriers, and
    ``cross_traffic`` vehicles on a side street that crosses ahead of the ego's path.

    Traffic in the lanes moves parallel to the ego, and for such motion a static-world reprojection
    is satisfied exactly by a wrongly scaled depth (s = v_ego / (v_ego - v_obj)), so no monocular
    temporal loss can see it; crossing traffic moves across the epipolar lines and can be seen.
    With ``cross_traffic=0`` and ``all_classes=False`` the random stream, and so the world, is the same
    as before either option. ``all_classes`` adds the other nuScenes detection classes (see
    :func:`_add_detection_classes`) from a random stream of their own. ``side_street`` (without crossing traffic)
    puts a side street anywhere from a quarter of the ego's path to 14 m beyond it, from a stream of its own.
    ``start_xy`` places the scene (the writer gives the scenes of one map disjoint cells); the draw it replaces is
    kept, so the rest of the world does not move in its own frame. Objects beside the road keep out of a side street
    (buildings, parked cars, barriers, and with ``all_classes`` the parked row, cycles and cones)."""
    speed = float(rng.uniform(3.0, 8.0))
    yaw_rate = float(rng.uniform(-0.01, 0.01))
    drawn_xy = rng.uniform(300.0, 1500.0, size=2)
    start_xy = drawn_xy if start_xy is None else np.asarray(start_xy, float)
    start_yaw = float(rng.uniform(-np.pi, np.pi))
    tmp = Scene(speed, yaw_rate, start_xy, start_yaw, *([np.zeros((0, 3))] * 2), np.zeros(0),
                np.zeros((0, 3)), np.zeros(0, int), np.zeros((0, 3)), seed, seed)
    length = speed * duration_s

    def frame_at(s: float):
        # Road frame at arc length s: position, tangent, left normal.
        t = s / max(speed, 1e-6)
        xy, yaw = tmp.ego_pose(t) if speed > 0 else (start_xy, start_yaw)
        tan = np.array([np.cos(yaw), np.sin(yaw)])
        return xy, tan, np.array([-tan[1], tan[0]]), yaw

    centers, sizes, yaws, vels, kinds, colors = [], [], [], [], [], []

    def add(s, lateral, wlh, kind, color, yaw_off=0.0, vel_along=0.0, vel_across=0.0):
        xy, tan, nrm, yaw = frame_at(s)
        p = xy + lateral * nrm
        centers.append([p[0], p[1], wlh[2] / 2.0])
        sizes.append(wlh)
        yaws.append(yaw + yaw_off)
        v = vel_along * tan + vel_across * nrm
        vels.append([v[0], v[1], 0.0])
        kinds.append(kind)
        colors.append(color)

    s_lo, s_hi = -40.0, length + 70.0
    # the side street: beyond the ego's last position (so no crossing vehicle ever meets the ego)
    # and within ~20 m of it (inside the cpu-tiny grid); buildings and parked cars leave it free
    cross_s = length + float(rng.uniform(6.0, 14.0)) if cross_traffic else None
    if cross_s is None and side_street:
        cross_s = float(np.random.default_rng([seed, SIDE_STREET_STREAM]).uniform(0.25 * length, length + 14.0))
    in_street = (lambda a, b: cross_s is not None and a < cross_s + CROSS_HALF_WIDTH_M and b > cross_s - CROSS_HALF_WIDTH_M)
    for side in (-1, 1):
        s = s_lo
        while s < s_hi:  # buildings
            ln = rng.uniform(8.0, 16.0)
            depth = rng.uniform(6.0, 12.0)
            h = rng.uniform(5.0, 16.0)
            lat = side * (rng.uniform(12.0, 16.0) + depth / 2)
            if not cross_traffic or not in_street(s, s + ln):  # the draws as for parked cars (below)
                color = rng.uniform(0.35, 0.85, 3)
                if not in_street(s, s + ln):
                    add(s + ln / 2, lat, [depth, ln, h], KIND_BUILDING, color)
            s += ln + rng.uniform(1.0, 5.0)
        s = s_lo
        while s < s_hi:  # parked cars
            # a crossing-traffic world skips the draws of a car its side street removes (its stream since it exists);
            # a side street alone removes the car after its draws, so the rest of the world stays as without it
            if rng.random() < 0.6 and (not cross_traffic or not in_street(s - 2.5, s + 2.5)):
                lat = side * rng.uniform(5.6, 6.4)
                wlh = [rng.uniform(1.7, 2.0), rng.uniform(3.9, 4.8), rng.uniform(1.4, 1.7)]
                color, yaw_off = rng.uniform(0.05, 0.95, 3), rng.uniform(-0.05, 0.05)
                if not in_street(s - 2.5, s + 2.5):
                    add(s, lat, wlh, KIND_VEHICLE, color, yaw_off=yaw_off)
            s += rng.uniform(6.0, 12.0)
        for _ in range(int(rng.integers(2, 5))):  # pedestrians on the sidewalk
            walk = rng.choice([0.0, 1.2, -1.2])
            add(rng.uniform(s_lo, s_hi), side * rng.uniform(8.0, 9.5), [0.6, 0.6, rng.uniform(1.6, 1.85)],
                KIND_PEDESTRIAN, rng.uniform(0.1, 0.9, 3), vel_along=walk)
        for _ in range(int(rng.integers(1, 3))):  # barriers on the kerb, beyond the parked cars
            s, lat = rng.uniform(s_lo, s_hi), side * rng.uniform(7.6, 7.9)
            if not in_street(s - 1.0, s + 1.0):
                add(s, lat, [0.5, 2.0, 1.0], KIND_BARRIER, np.array([0.9, 0.5, 0.1]))
    # traffic at constant velocity in the neighbouring lanes (the ego drives on the path itself, so
    # no vehicle ever overlaps it): same direction on the right, oncoming on the left
    for _ in range(int(rng.integers(3, 7))):
        same = rng.random() < 0.5
        v = speed + rng.uniform(-2.5, 3.0) if same else -rng.uniform(4.0, 9.0)
        add(rng.uniform(s_lo + 10, s_hi), LANE_OFFSET_M * (-1 if same else 1),
            [rng.uniform(1.8, 2.0), rng.uniform(4.0, 4.8), rng.uniform(1.45, 1.75)],
            KIND_VEHICLE, rng.uniform(0.05, 0.95, 3), vel_along=v)
    # two lanes on the side street, each car seen crossing during the scene; they do not yield to the lane
    # traffic, so two boxes may briefly interpenetrate (the ray caster shows the nearest surface)
    for i in range(cross_traffic):
        lane = 1 if i % 2 == 0 else -1
        v = lane * rng.uniform(4.0, 9.0)
        lat0 = -v * duration_s / 2 + rng.uniform(-8.0, 8.0) - 12.0 * (i // 2) * np.sign(v)
        add(cross_s + lane * CROSS_LANE_OFFSET_M, lat0, [rng.uniform(1.8, 2.0), rng.uniform(4.0, 4.8), rng.uniform(1.45, 1.75)],
            KIND_VEHICLE, rng.uniform(0.05, 0.95, 3), yaw_off=np.pi / 2, vel_across=v)
    if all_classes:
        withheld = []  # footprints of objects a side street keeps out: still "taken", so the rest is placed as without it

        def footprint(s, lateral, wlh, yaw_off):
            xy, _, nrm, yaw = frame_at(s)
            return _rectangle(xy + lateral * nrm, wlh, yaw + yaw_off)

        def fits(s, lateral, wlh, yaw_off):
            mine = footprint(s, lateral, wlh, yaw_off)
            return not any(footprints_overlap(mine, _rectangle(np.asarray(c[:2]), w, y))
                           for c, w, y in zip(centers, sizes, yaws)) and \
                not any(footprints_overlap(mine, r) for r in withheld)

        def place(s, lateral, wlh, kind, color, yaw_off=0.0, vel_along=0.0):
            if abs(lateral) > sm.ROAD_HALF_WIDTH_M and in_street(s - wlh[1] / 2, s + wlh[1] / 2):
                withheld.append(footprint(s, lateral, wlh, yaw_off))  # beside the road, but in the side street
            else:
                add(s, lateral, wlh, kind, color, yaw_off=yaw_off, vel_along=vel_along)

        _add_detection_classes(np.random.default_rng([seed, 7919]), place, fits, s_lo, s_hi, speed)
    layout = sm.street_layout(sm.RoadFrame.of_path(start_xy, start_yaw, speed, yaw_rate), -sm.MAP_BEHIND_M,
                              length + sm.MAP_AHEAD_M, cross_s)
    return Scene(speed, yaw_rate, start_xy, start_yaw, np.array(centers, float), np.array(sizes, float),
                 np.array(yaws, float), np.array(vels, float), np.array(kinds, int), np.array(colors, float),
                 seed, seed + 17, layout)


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


def box_rotations(yaw: np.ndarray) -> np.ndarray:  # [M] -> [M, 3, 3]
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((len(yaw), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def cast(scene: Scene, t: float, origin: np.ndarray, dirs: np.ndarray, max_dist: float = 150.0,
         forward: np.ndarray | None = None, cos_half_fov: float = -1.0):
    """Cast rays ``origin [3] + s * dirs [P, 3]`` at scene time t.

    ``forward``/``cos_half_fov`` optionally cull boxes outside a view cone (exact: a box is kept
    when any part of its bounding sphere can be inside the cone).
    Returns (s [P] with inf for sky, hit [P] object index / HIT_GROUND / HIT_SKY,
    local [P, 3] hit point in the object's frame (world point for the ground),
    normal_axis [P] (0/1/2 box face axis; 2 for ground)).
    """
    P = len(dirs)
    best = np.full(P, np.inf)
    hit = np.full(P, HIT_SKY, dtype=np.int64)
    dz = dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s_g = np.where(dz < -_DIR_EPS, -origin[2] / dz, np.inf)
    g = s_g < best
    best[g] = s_g[g]
    hit[g] = HIT_GROUND
    axis = np.full(P, 2, dtype=np.int64)

    centers = scene.centers(t)
    half = scene.size_wlh[:, [1, 0, 2]] / 2.0  # box frame: x along length, y along width
    rad = np.linalg.norm(half, axis=1)
    rel = centers - origin[None]
    dist = np.linalg.norm(rel, axis=1)
    keep = dist < max_dist + rad
    if forward is not None:
        # angle between the cone axis and the sphere centre, minus the sphere's angular radius
        cosang = rel @ forward / np.maximum(dist, 1e-9)
        ang = np.arccos(np.clip(cosang, -1, 1)) - np.arcsin(np.clip(rad / np.maximum(dist, 1e-9), 0, 1))
        keep &= (dist <= rad) | (ang < np.arccos(np.clip(cos_half_fov, -1, 1)))
    idx = np.nonzero(keep)[0]
    if len(idx):
        c, s_ = np.cos(scene.yaw[idx]), np.sin(scene.yaw[idx])
        ro = origin[None] - centers[idx]                        # [m, 3]
        o_l = np.stack([c * ro[:, 0] + s_ * ro[:, 1], -s_ * ro[:, 0] + c * ro[:, 1], ro[:, 2]], 1)
        dx, dy = dirs[:, 0:1], dirs[:, 1:2]
        tmin = np.full((P, len(idx)), -np.inf)
        tmax = np.full((P, len(idx)), np.inf)
        ax_arg = np.zeros((P, len(idx)), np.int8)
        for a, d_a in enumerate((c * dx + s_ * dy, -s_ * dx + c * dy, np.broadcast_to(dirs[:, 2:3], (P, len(idx))))):
            d_a = np.where(np.abs(d_a) < _DIR_EPS, _DIR_EPS, d_a)
            inv = 1.0 / d_a
            t1 = (-half[idx, a] - o_l[:, a]) * inv
            t2 = (half[idx, a] - o_l[:, a]) * inv
            lo = np.minimum(t1, t2)
            upd = lo > tmin
            tmin = np.where(upd, lo, tmin)
            ax_arg = np.where(upd, np.int8(a), ax_arg)
            tmax = np.minimum(tmax, np.maximum(t1, t2))
        ok = (tmax >= tmin) & (tmin > 0)
        tmin = np.where(ok, tmin, np.inf)                        # [P, m]
        j = tmin.argmin(1)
        ar = np.arange(P)
        s_b = tmin[ar, j]
        b = s_b < best
        best[b] = s_b[b]
        hit[b] = idx[j[b]]
        axis[b] = ax_arg[ar, j][b]
    fin = np.isfinite(best)
    pts = origin[None] + np.where(fin, best, 0.0)[:, None] * dirs
    local = pts.copy()
    bi = hit >= 0
    if bi.any():
        R = box_rotations(scene.yaw[hit[bi]])
        local[bi] = np.einsum("pji,pj->pi", R, pts[bi] - centers[hit[bi]])
    return best, hit, local, axis


def shade(scene: Scene, hit: np.ndarray, local: np.ndarray, axis: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """RGB in [0, 1] for cast rays: textured, Lambert-shaded, view-independent (photo-consistent)."""
    P = len(hit)
    rgb = np.zeros((P, 3))
    sky = hit == HIT_SKY
    if sky.any():
        d = dirs[sky] / np.linalg.norm(dirs[sky], axis=1, keepdims=True)
        e = np.clip(d[:, 2], 0, 1)[:, None]
        rgb[sky] = (1 - e) * np.array([0.78, 0.82, 0.9]) + e * np.array([0.35, 0.55, 0.85])
    gr = hit == HIT_GROUND
    if gr.any():
        rgb[gr] = ground_colour(scene, local[gr, :2]) * (AMBIENT + (1 - AMBIENT) * SUN[2])
    bx = hit >= 0
    if bx.any():
        h = hit[bx]
        loc = local[bx]
        ax = axis[bx]
        half = scene.size_wlh[h][:, [1, 0, 2]] / 2.0
        # face coordinates: the two box axes other than the normal axis
        u = np.where(ax == 0, loc[:, 1], loc[:, 0])
        v = np.where(ax == 2, loc[:, 1], loc[:, 2])
        seed = h * 3 + ax + scene.seed * 1000
        n = fbm(u, v, seed, 1.5, 3)
        col = scene.color[h] * (0.55 + 0.8 * n)[:, None]
        kind = scene.kind[h]
        # building windows and vehicle glass: strong, structured texture
        win = ((kind == KIND_BUILDING) & (ax != 2) & (np.mod(u, 2.6) > 0.7) & (np.mod(v, 3.2) > 1.1)
               | np.isin(kind, VEHICLE_KINDS) & (ax != 2) & (loc[:, 2] > 0.05 * half[:, 2]))
        col[win] = col[win] * 0.35 + np.array([0.1, 0.15, 0.25])
        sign = np.sign(np.take_along_axis(loc / half, ax[:, None], 1)[:, 0])
        nrm_local = np.zeros((len(h), 3))
        nrm_local[np.arange(len(h)), ax] = sign
        nrm = np.einsum("pij,pj->pi", box_rotations(scene.yaw[h]), nrm_local)
        lam = AMBIENT + (1 - AMBIENT) * np.clip(nrm @ SUN, 0, 1)
        rgb[bx] = col * lam[:, None]
    return np.clip(rgb, 0.0, 1.0)


# ground materials (street_map surface codes): base colour and how strongly the fine noise modulates it; asphalt and
# sidewalk keep the texture depth of the earlier uniform ground (x 0.55-1.45), which the photometric losses learn from
TERRAIN_RGB = (np.array([0.30, 0.37, 0.18]), np.array([0.44, 0.37, 0.24]))  # grass and soil, mixed by coarse noise
SURFACE_RGB = {sm.SIDEWALK: (np.array([0.58, 0.56, 0.52]), 0.9), sm.ASPHALT: (np.array([0.30, 0.30, 0.32]), 0.9),
               sm.PAINT_WHITE: (np.array([0.86, 0.86, 0.83]), 0.15), sm.PAINT_YELLOW: (np.array([0.86, 0.68, 0.16]), 0.15)}


def ground_colour(scene: Scene, xy: np.ndarray) -> np.ndarray:  # [P, 2] global -> [P, 3] unlit RGB
    """The street map's materials (terrain, sidewalk, asphalt, white and yellow paint), each textured with value
    noise so that every surface has the texture photometric losses need."""
    x, y = xy[:, 0], xy[:, 1]
    n1 = fbm(x, y, scene.ground_seed, 0.08, 2)[:, None]
    n2 = fbm(x, y, scene.ground_seed + 1, 1.2, 3)[:, None]
    out = ((1 - n1) * TERRAIN_RGB[0] + n1 * TERRAIN_RGB[1]) * (0.55 + 0.9 * n2)
    code = scene.layout.surface(xy) if scene.layout is not None else np.full(len(xy), sm.TERRAIN)  # no street
    for c, (base, amount) in SURFACE_RGB.items():
        m = code == c
        out[m] = base * (1 - amount / 2 + amount * n2[m])
    return out


def velocity_of(scene: Scene, hit: np.ndarray) -> np.ndarray:  # [P] -> [P, 3]
    v = np.zeros((len(hit), 3))
    bx = hit >= 0
    v[bx] = scene.velocity[hit[bx]]
    return v


def occupancy(scene: Scene, t: float, T_global_ego: np.ndarray, grid_min, grid_max, voxel) -> tuple[np.ndarray, np.ndarray]:
    """Semantic occupancy [X, Y, Z] (uint8 labels) and per-voxel world velocity [X, Y, Z, 2]
    of the voxel grid in the ego frame at time t (voxel centres tested against the analytic world)."""
    grid_min, grid_max = np.asarray(grid_min, float), np.asarray(grid_max, float)
    dims = np.round((grid_max - grid_min) / voxel).astype(int)
    axes = [grid_min[i] + (np.arange(dims[i]) + 0.5) * voxel for i in range(3)]
    ctr = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    glob = ctr @ T_global_ego[:3, :3].T + T_global_ego[:3, 3]
    labels = np.zeros(len(ctr), np.uint8)
    vel = np.zeros((len(ctr), 2), np.float32)
    zc = glob[:, 2]
    labels[np.abs(zc) <= voxel / 2] = LABEL_GROUND
    labels[zc < -voxel / 2] = LABEL_GROUND  # below the road surface is solid
    centers = scene.centers(t)
    half = scene.size_wlh[:, [1, 0, 2]] / 2.0
    R = box_rotations(scene.yaw)
    reach = np.linalg.norm(grid_max[:2] - grid_min[:2]) / 2 + np.linalg.norm(half, axis=1)
    ego_xy = T_global_ego[:2, 3]
    for m in np.nonzero(np.linalg.norm(centers[:, :2] - ego_xy, axis=1) < reach)[0]:
        loc = (glob - centers[m]) @ R[m]
        inside = np.all(np.abs(loc) <= half[m], axis=1)
        labels[inside] = KIND_LABEL[int(scene.kind[m])]
        vel[inside] = scene.velocity[m, :2]
    return labels.reshape(*dims), vel.reshape(*dims, 2)
