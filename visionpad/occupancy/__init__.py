"""3D semantic occupancy in the Occ3D-nuScenes format: classes and grid, the labels.npz reader and
writer, and the Occ3D metric (confusion matrix over camera-visible voxels)."""
