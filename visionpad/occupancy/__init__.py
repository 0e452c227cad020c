"""The semantic-occupancy task's pure pieces (Occ3D-nuScenes format): classes and grid, the labels.npz reader and
writer, the Occ3D metric (confusion matrix over camera-visible voxels), the per-voxel head (``head``), the model
(``model``) and its losses (``loss``). Its training pieces are in ``visionpad.train.tasks.occupancy``."""
