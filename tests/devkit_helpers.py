"""Independent references built from the devkit's own records and its own quaternion library."""

import numpy as np
from pyquaternion import Quaternion


def T_devkit(rec) -> np.ndarray:
    """4x4 from a devkit record (translation, rotation w,x,y,z), composed with pyquaternion."""
    M = np.eye(4)
    M[:3, :3] = Quaternion(rec["rotation"]).rotation_matrix
    M[:3, 3] = rec["translation"]
    return M
