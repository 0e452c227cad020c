"""The detection task's pure pieces: classes, CenterPoint-style targets and decoding, the official nuScenes
submission format, the BEV head (``head``), the encoder + head model (``model``) and its losses (``loss``). Its
training pieces are in ``visionpad.train.tasks.detection``."""
