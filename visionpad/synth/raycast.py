"""An exact numpy ray caster of the synthetic world's scenes (``synth.world``): the colour, the camera-z depth,
the world velocity and the object id of every ray, and the occupancy of a voxel grid, so that images, LiDAR and
ground truth come from one consistent model."""

from __future__ import annotations

import numpy as np

from visionpad.synth import street_map as sm
from visionpad.synth.texture import fbm
from visionpad.synth.world import (HIT_GROUND, HIT_SKY, KIND_BUILDING, KIND_LABEL, LABEL_GROUND,
                                   VEHICLE_KINDS, Scene)

SUN = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
AMBIENT = 0.45
# Rays are cast with d = R @ K^-1 [u, v, 1], whose camera z is 1, so the ray parameter is the
# camera-z depth. Slabs divide by direction components; this keeps them finite.
_DIR_EPS = 1e-12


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
