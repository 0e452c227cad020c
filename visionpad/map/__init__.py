"""BEV map segmentation: the map layers of the nuScenes map expansion as vectors, their rasterisation on a BEV
canvas, and the two public protocols' metrics (BEVFusion's per-class IoU, UniAD's lanes IoU)."""
