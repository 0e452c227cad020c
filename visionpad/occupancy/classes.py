"""The Occ3D-nuScenes class set, grid and colour map.

Facts of the Occ3D-nuScenes release (Tian et al., NeurIPS 2023 datasets track; the CVPR 2023 occupancy
challenge): 18 labels, 0-16 the nuScenes-lidarseg 16-class set plus ``others`` (0), 17 = ``free``;
range [-40, -40, -1, 40, 40, 5.4] m, 0.4 m voxels, a [200, 200, 16] volume indexed (x, y, z), in the
ego frame of the key frame (the ego pose of the sample's LIDAR_TOP sample_data; see conventions.py).
"""

from __future__ import annotations

import numpy as np

OCC3D_CLASSES = ("others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
                 "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain",
                 "manmade", "vegetation", "free")
NUM_CLASSES = len(OCC3D_CLASSES)          # 18
FREE = OCC3D_CLASSES.index("free")        # 17
SEMANTIC_CLASSES = tuple(range(FREE))     # the 17 classes the mIoU averages (free is left out)
(OTHERS, BARRIER, BICYCLE, BUS, CAR, CONSTRUCTION_VEHICLE, MOTORCYCLE, PEDESTRIAN, TRAFFIC_CONE, TRAILER, TRUCK,
 DRIVEABLE_SURFACE, OTHER_FLAT, SIDEWALK, TERRAIN, MANMADE, VEGETATION) = range(FREE)

OCC3D_GRID_MIN = (-40.0, -40.0, -1.0)
OCC3D_GRID_MAX = (40.0, 40.0, 5.4)
OCC3D_VOXEL_M = 0.4
OCC3D_DIMS = (200, 200, 16)
LABEL_ARRAYS = ("semantics", "mask_lidar", "mask_camera")

# nuScenes annotation category -> Occ3D label (the lidarseg 16-class mapping, for the annotated classes)
CATEGORY_TO_OCC3D = {
    "movable_object.barrier": BARRIER, "vehicle.bicycle": BICYCLE, "vehicle.bus.bendy": BUS,
    "vehicle.bus.rigid": BUS, "vehicle.car": CAR, "vehicle.construction": CONSTRUCTION_VEHICLE,
    "vehicle.motorcycle": MOTORCYCLE, "human.pedestrian.adult": PEDESTRIAN, "human.pedestrian.child": PEDESTRIAN,
    "human.pedestrian.construction_worker": PEDESTRIAN, "human.pedestrian.police_officer": PEDESTRIAN,
    "movable_object.trafficcone": TRAFFIC_CONE, "vehicle.trailer": TRAILER, "vehicle.truck": TRUCK,
}

# RGB colour of each label, the palette of the Occ3D / SurroundOcc visualisations (free drawn as background)
OCC3D_COLORS_RGB = np.array([
    [0, 0, 0], [255, 120, 50], [255, 192, 203], [255, 255, 0], [0, 150, 245], [0, 255, 255], [200, 180, 0],
    [255, 0, 0], [255, 240, 150], [135, 60, 0], [160, 32, 240], [255, 0, 255], [139, 137, 137], [75, 0, 75],
    [150, 240, 80], [230, 230, 250], [0, 175, 0], [255, 255, 255]], np.uint8)


def occ3d_voxel_centres() -> np.ndarray:
    """Centres [X, Y, Z, 3] (float64, metres) of the Occ3D grid: ``min + (index + 0.5) * 0.4``."""
    axes = [OCC3D_GRID_MIN[i] + (np.arange(OCC3D_DIMS[i]) + 0.5) * OCC3D_VOXEL_M for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)
