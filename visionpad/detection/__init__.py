"""3D object detection on the volume: classes, CenterPoint-style targets and decoding, the official
nuScenes submission format. Pure functions (numpy / torch); the head module lives in
``visionpad.model.detection_head``, the losses in ``visionpad.losses.detection``."""
