"""The map layers stored per key frame, the model's output channels and the two public protocols.

Stored layers (``prep``, vectors in the key frame's reference frame): the devkit's polygon layers
``drivable_area, road_segment, lane, ped_crossing, walkway, stop_line, carpark_area`` and line layers
``road_divider, lane_divider``, clipped to the patch, plus two derived line layers, each following UniAD's
vectorised local map (OpenDriveLab/UniAD ``VectorizedLocalMap``):

* ``contour``: the boundary of the union of ``road_segment`` and ``lane`` polygons (their exteriors and holes), the
  part inside the patch;
* ``ped_crossing_edge``: the two longest edges of each ``ped_crossing`` polygon's exterior.

Model channels (``MAP_CLASSES``), one sigmoid each (the layers overlap: a zebra lies on the drivable area):

* BEVFusion's six (mit-han-lab/bevfusion ``LoadBEVSegmentation``, its nuScenes map config):
  ``drivable_area, ped_crossing, walkway, stop_line, carpark_area`` (filled polygons) and ``divider``
  (``road_divider`` + ``lane_divider`` lines, 2 cells wide: the devkit's ``get_map_mask`` draws them with OpenCV at
  thickness 2 on BEVFusion's 200 x 200 canvas);
* UniAD's thing classes (its ``preprocess_map``: lines of thickness 2 on its 200 x 200 canvas): ``divider`` (the
  same channel), ``ped_crossing_edge``, ``contour``; its stuff class is ``drivable_area``.

Our rasteriser's rule is exact (``map.raster``): a line of width 2 is the cells whose centre lies within one cell of
it, a polygon the cells whose centre lies inside it.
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
LINE_WIDTH_CELLS = 2          # the devkit's mask_for_lines and UniAD's preprocess_map (200-cell canvases): thickness 2
UNIAD_FILTER_EXTRA_CELLS = 4  # UniAD's overlap filter draws each class thickness + 4 wide

# picture colours (RGB) per channel
MAP_COLOURS = {"drivable_area": (166, 206, 227), "ped_crossing": (251, 154, 153), "walkway": (178, 223, 138),
               "stop_line": (227, 26, 28), "carpark_area": (253, 191, 111), "divider": (255, 127, 0),
               "ped_crossing_edge": (202, 178, 214), "contour": (106, 61, 154)}
