"""The BEV map segmentation task's pure pieces: the map layers of the nuScenes map expansion as vectors, their
rasterisation on a BEV canvas, the two public protocols' metrics (BEVFusion's per-class IoU, UniAD's lanes IoU), the
BEV head (``head``), the model (``model``) and its loss (``loss``). Its training pieces are in
``visionpad.train.tasks.map``."""
