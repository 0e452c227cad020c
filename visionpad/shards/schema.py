"""The versioned Arrow schema of VisionPAD shards (documented in README.md, "Shard format").

A shard is two uncompressed Arrow IPC *files* (memory-mappable) holding whole scenes:
``<name>.cams.arrow`` (one row per camera image, key frames and sweeps) and
``<name>.keyframes.arrow`` (one row per key frame: LIDAR_TOP points, annotation boxes, the map expansion's
vectors around the key frame when the dataroot has it, and, with ``prep --occ-root``, the Occ3D occupancy labels).

Beside the shards, ``cams_meta.arrow`` holds the per-image metadata columns of every cams table (``CAMS_META_COLUMNS``,
one record batch per shard, in index order): what a reader needs before its first sample, in one contiguous file,
where the cams tables interleave it with the JPEG bytes (a cold start then reads it in one pass instead of a seek
per record batch). It is derived: a folder without it (written before it existed) is read from the cams tables.
"""

import pyarrow as pa

SCHEMA_VERSION = "visionpad-shards/3"  # 2: the key-frame table gained occ_labels, occ_class_counts; 3: map_*
CAM_BATCH_ROWS = 32
KEYFRAME_BATCH_ROWS = 16

mat3 = pa.list_(pa.float64(), 9)
mat4 = pa.list_(pa.float64(), 16)
vec3 = pa.list_(pa.float64(), 3)
vec4 = pa.list_(pa.float64(), 4)

CAM_SCHEMA = pa.schema([
    ("token", pa.string()),            # sample_data token
    ("scene_token", pa.string()),
    ("scene_name", pa.string()),
    ("sample_token", pa.string()),      # key frame: its sample; sweep: as the devkit says (next sample)
    ("channel", pa.string()),
    ("timestamp_us", pa.int64()),
    ("is_key_frame", pa.bool_()),
    ("prev_token", pa.string()),        # same camera, "" at scene start
    ("next_token", pa.string()),
    ("prev_gap_us", pa.int64()),        # -1 where there is no neighbour
    ("next_gap_us", pa.int64()),
    ("K", mat3),                        # row-major 3x3, OpenCV convention (integer = pixel centre), for width x height
    ("T_ego_cam", mat4),                # row-major 4x4 from this image's own calibrated_sensor
    ("T_global_ego", mat4),             # row-major 4x4 from this image's own ego_pose
    ("width", pa.int32()),              # of the stored JPEG
    ("height", pa.int32()),
    ("source_width", pa.int32()),       # of the original image
    ("source_height", pa.int32()),
    ("filename", pa.string()),          # relative to the dataroot
    ("ego_pose_token", pa.string()),
    ("calibrated_sensor_token", pa.string()),
    ("jpeg", pa.large_binary()),
], metadata={"schema_version": SCHEMA_VERSION})

# the cams columns every reader needs before its first sample (``datasets.meta``), stored apart in cams_meta.arrow
CAMS_META_COLUMNS = ("token", "scene_token", "scene_name", "sample_token", "channel", "timestamp_us", "is_key_frame",
                     "prev_token", "next_token", "K", "T_ego_cam", "T_global_ego", "width", "height")
CAMS_META_SCHEMA = pa.schema([CAM_SCHEMA.field(c) for c in CAMS_META_COLUMNS],
                             metadata={"schema_version": SCHEMA_VERSION})
CAMS_META_NAME = "cams_meta.arrow"

BOX_TYPE = pa.struct([
    ("token", pa.string()),
    ("instance_token", pa.string()),
    ("category", pa.string()),
    ("attribute", pa.string()),         # first attribute name, "" if none
    ("center", vec3),                    # global frame, metres
    ("size_wlh", vec3),                  # nuScenes order: width, length, height
    ("rotation_wxyz", vec4),             # global frame
    ("velocity", vec3),                  # global frame m/s from NuScenes.box_velocity (nan if unknown)
    ("num_lidar_pts", pa.int32()),
])

MAP_ELEMENT_TYPE = pa.struct([
    ("layer", pa.string()),              # visionpad.map.classes.STORED_LAYERS
    ("token", pa.string()),              # the devkit record's token ("" for a derived contour)
    ("rings", pa.list_(pa.list_(pa.float32()))),  # flat x, y, x, y, ... metres in map_T_global_ref's frame:
                                                  # a polygon's exterior then its holes, or one polyline
])

KEYFRAME_SCHEMA = pa.schema([
    ("sample_token", pa.string()),
    ("scene_token", pa.string()),
    ("scene_name", pa.string()),
    ("timestamp_us", pa.int64()),
    ("prev_sample", pa.string()),
    ("next_sample", pa.string()),
    ("cam_channels", pa.list_(pa.string())),
    ("cam_tokens", pa.list_(pa.string())),
    ("lidar_token", pa.string()),        # "" when the dataset has no LIDAR_TOP
    ("lidar_T_ego_lidar", mat4),
    ("lidar_T_global_ego", mat4),
    ("num_points", pa.int64()),
    ("points", pa.large_binary()),       # float32 little-endian [num_points, 5]: x, y, z (lidar frame), intensity, ring
    ("boxes", pa.list_(BOX_TYPE)),
    ("occ_labels", pa.large_binary()),   # the key frame's Occ3D labels.npz bytes as the user's file holds them
                                         # (compressed npz: semantics, mask_lidar, mask_camera); empty = no labels
    ("occ_class_counts", pa.list_(pa.int64())),  # [18] camera-visible voxels per Occ3D label; [] = no labels
    ("map_location", pa.string()),       # the log's location; "" = no map expansion file for it
    ("map_T_global_ref", mat4),          # the planar frame of map_elements: the key frame's first-camera ego pose
                                         # with z, roll and pitch dropped (identity without a map)
    ("map_elements", pa.list_(MAP_ELEMENT_TYPE)),  # the map inside the BEV patch (prep.map_vectors)
], metadata={"schema_version": SCHEMA_VERSION})
