"""The map layers stored per key frame, the model's output channels and the two public protocols.

Stored layers (``prep``, vectors in the key frame's reference frame): the devkit's polygon layers
``drivable_area, road_segment, lane, ped_crossing, walkway, stop_line, carpark_area`` and line layers
``road_divider, lane_divider``, clipped to the patch, plus two derived line layers, each following UniAD's
vectorised local map (OpenDriveLab/UniAD ``VectorizedLocalMap``):

* ``contour``: the boundary of the union of ``road_segment`` and ``lane`` polygons (exteriors clockwise, holes
  counter-clockwise), built as UniAD builds it on its own patch (``UNIAD_PATCH_M`` around the reference pose, the
  part inside it shrunk by 0.2 m; ``CONTOUR_RULE`` in index.json says so);
* ``ped_crossing_edge``: the two longest edges of each ``ped_crossing`` polygon's exterior.

Model channels (``MAP_CLASSES``), one sigmoid each (the layers overlap: a zebra lies on the drivable area):

* BEVFusion's six (mit-han-lab/bevfusion ``LoadBEVSegmentation``, its nuScenes map config):
  ``drivable_area, ped_crossing, walkway, stop_line, carpark_area`` (filled polygons) and ``divider``
  (``road_divider`` + ``lane_divider`` lines), drawn as the devkit's ``get_map_mask`` draws them;
* UniAD's thing classes (its ``preprocess_map``): ``divider`` (the same channel; UniAD's own re-sampled drawing of
  it is its ground truth), ``ped_crossing_edge``, ``contour``; its stuff class is ``drivable_area``.

How each is drawn: ``map.targets`` (the published masks by default, ``map.published``; the exact centre-inside rule,
``map.raster``, as the option ``map_masks=centre-inside``).
"""

from __future__ import annotations

POLYGON_LAYERS = ("drivable_area", "road_segment", "lane", "ped_crossing", "walkway", "stop_line", "carpark_area")
LINE_LAYERS = ("road_divider", "lane_divider")
DERIVED_LAYERS = ("contour", "ped_crossing_edge")
STORED_LAYERS = POLYGON_LAYERS + LINE_LAYERS + DERIVED_LAYERS
LINE_KINDS = frozenset(LINE_LAYERS + DERIVED_LAYERS)   # layers whose rings are open polylines

BEVFUSION_CLASSES = ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider")
UNIAD_THINGS = ("divider", "ped_crossing_edge", "contour")   # UniAD's label order (its overlap filter's priority)
UNIAD_STUFF = ("drivable_area",)
MAP_CLASSES = BEVFUSION_CLASSES + ("ped_crossing_edge", "contour")
NUM_MAP_CLASSES = len(MAP_CLASSES)

# channel -> the stored layers drawn into it (polygons filled, lines drawn LINE_WIDTH_CELLS wide)
CHANNEL_LAYERS = {"drivable_area": ("drivable_area",), "ped_crossing": ("ped_crossing",), "walkway": ("walkway",),
                  "stop_line": ("stop_line",), "carpark_area": ("carpark_area",),
                  "divider": ("road_divider", "lane_divider"), "ped_crossing_edge": ("ped_crossing_edge",),
                  "contour": ("contour",)}
LINE_WIDTH_CELLS = 2          # centre-inside lines: 2 cells wide, as the published thickness 2
UNIAD_PATCH_M = 102.4         # UniAD's patch_size: its contours are built on this patch around the pose
CONTOUR_RULE = f"uniad:{UNIAD_PATCH_M:g}"   # index.json map.contour: how prep built the stored contours
UNIAD_FILTER_EXTRA_CELLS = 4  # UniAD's overlap filter draws each class thickness + 4 wide

# picture colours (RGB) per channel
MAP_COLOURS = {"drivable_area": (166, 206, 227), "ped_crossing": (251, 154, 153), "walkway": (178, 223, 138),
               "stop_line": (227, 26, 28), "carpark_area": (253, 191, 111), "divider": (255, 127, 0),
               "ped_crossing_edge": (202, 178, 214), "contour": (106, 61, 154)}
