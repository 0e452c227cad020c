"""The conventions of the whole project, written once.

Shape glossary (used in every `# [..]` shape comment)
-----------------------------------------------------
``B`` batch, ``V`` cameras (views), ``H, W`` image height/width, ``C`` channels,
``X, Y, Z`` voxel grid, ``N`` Gaussians, ``P`` pixels/rays, ``D`` rendered channels,
``S`` adjacent (source) frames, ``M`` points.

Frames and poses
----------------
* Frames: ``cam`` (OpenCV: x right, y down, z forward), ``ego`` (x forward, y left, z up),
  ``lidar`` and ``global`` (the log's map frame), exactly as nuScenes.
* Poses are 4x4 homogeneous matrices named ``T_<to>_<from>``: ``T_ego_cam`` maps camera-frame
  points into the ego frame (nuScenes ``calibrated_sensor``), ``T_global_ego`` maps ego-frame
  points into the global frame (nuScenes ``ego_pose`` of *that* sample_data).
* ``T_camadj_cam = inv(T_global_ego_adj @ T_ego_cam_adj) @ T_global_ego @ T_ego_cam`` maps
  current-camera points into the adjacent camera (photometric reprojection);
  ``T_egoadj_ego = inv(T_global_ego_adj) @ T_global_ego`` maps current-ego points into the
  adjacent ego frame (voxel warping).
* ``viewmat`` (rasterizer input) is world->camera, i.e. ``T_cam_world``.

Quaternions
-----------
(w, x, y, z), real part first, as nuScenes, pyquaternion, kornia and gsplat. Never scipy's default.

Pixel centres
-------------
* Shards, datasets and every ``K`` a user sees follow nuScenes/OpenCV: the centre of pixel
  column ``u`` is at continuous coordinate ``u`` (integer = pixel centre).
* The rasterizer (gsplat's convention) samples pixel (i, j) at (i + 0.5, j + 0.5) in its ``K``.
  The one conversion between the two is :func:`visionpad.geometry.camera.K_opencv_to_raster`
  (adds 0.5 to cx, cy); it is called where cameras are built for rendering, nowhere else.
* Resizing an image by (sx, sy) with pixel-area semantics (cv2.resize, align_corners=False) maps
  ``fx' = sx*fx, cx' = sx*(cx + 0.5) - 0.5`` (same for y): :func:`visionpad.geometry.camera.scale_K`.

Voxel grids
-----------
Stored as ``[B, C, X, Y, Z]``; voxel (i, j, k) has its centre at
``min + (index + 0.5) * voxel_size``. ``grid_sample`` on a 5-D input ``[N, C, D, H, W]`` reads
``grid[..., 0]`` along W, ``grid[..., 1]`` along H and ``grid[..., 2]`` along D: with X, Y, Z
stored as D, H, W the grid's last axis holds normalised (z, y, x).
See :func:`visionpad.geometry.voxels.metric_to_grid_sample`.

Boxes
-----
Annotations (shards, submissions) are global-frame nuScenes boxes: centre, size (w, l, h), rotation
quaternion. Models and their targets use the *reference ego frame*, the ego pose of the current
frame's first camera (CAM_FRONT), the frame the volume lives in; there a box is centre (x, y, z),
size (w, l, h), yaw about +z measured from +x (heading = the length axis), velocity (vx, vy) m/s.
The LIDAR_TOP key frame's ego pose is another frame (its sweep and CAM_FRONT's exposure are ~35 ms
apart); the devkit measures detection ranges from it.

Occupancy
---------
Occ3D-nuScenes labels (``gts/<scene>/<sample_token>/labels.npz``: ``semantics``, ``mask_lidar``,
``mask_camera``, uint8 [200, 200, 16] indexed (x, y, z)) live on the grid [-40, 40] x [-40, 40] x [-1, 5.4] m
with 0.4 m voxels in the ego frame of the key frame's LIDAR_TOP sample_data (its ego pose, the
``ego2global`` of Occ3D's and mmdetection3d's infos), voxel centres at ``min + (index + 0.5) * 0.4``.
Models predict in the reference ego frame; ``T_ref_occ = inv(T_global_ref) @ T_global_ego(LIDAR_TOP)``
maps the labels' voxel centres into it (``datasets.adjacent``). See ``visionpad.occupancy.classes``.

Map layers
----------
The map expansion's geometry is stored per key frame in the planar *map reference frame*: the key frame's CAM_FRONT
ego pose with z, roll and pitch dropped (x, y, yaw), x forward, y left (``prep.map_vectors``); the dataset moves the
vectors into the (augmented) reference ego frame with ``T_ref_mapref`` and rasterises them on a BEV canvas indexed
``[X, Y]`` like the voxel grid, cell (i, j) centred at ``(x_min + (i + 0.5) * cell, y_min + (j + 0.5) * cell)``
(``visionpad.map.canvas``). The public code uses other frames for the same geometry: BEVFusion takes the patch in the
LIDAR_TOP sensor's pose (its masks ``[C, x, y]`` in the lidar frame, x right and y forward on nuScenes' rig), UniAD
in the LIDAR_TOP key frame's ego pose, rotated to image axes.

Cameras
-------
A rig's cameras are the ``camera`` sensors of its sensor table, any number and any names, in the order of
:func:`camera_order`: the nuScenes six in nuScenes order first, then any others by name (Lyft's
``CAM_FRONT_ZOOMED`` after them, a converted rig's ``CAMERA_0..7`` in name order). The first camera of that order is
the *reference camera*: its ego pose is the frame of the model's volume (on nuScenes, CAM_FRONT).

Time
----
Timestamps are integer microseconds (int64); time differences for velocities are seconds (float). Tables that write
float microseconds (Lyft) are rounded to the nearest microsecond at prep (ties to even).
"""

CAMERA_CHANNELS = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
"""The six nuScenes cameras in the order the converters (and our shards) use."""


def camera_order(channels) -> list[str]:
    """The distinct ``channels``: the nuScenes cameras in ``CAMERA_CHANNELS`` order, then any others by name."""
    present = set(channels)
    return [c for c in CAMERA_CHANNELS if c in present] + sorted(present - set(CAMERA_CHANNELS))


def select_cameras(present: list[str], cameras) -> tuple[list[str], list[str]]:
    """(the ``cameras`` of ``present`` in ``present``'s order, or all of ``present`` when ``cameras`` is empty; the
    names of ``cameras`` that ``present`` lacks)."""
    if not cameras:
        return list(present), []
    wanted = set(cameras)
    return [c for c in present if c in wanted], [c for c in cameras if c not in set(present)]

LIDAR_CHANNEL = "LIDAR_TOP"
