"""The official nuScenes detection submission (``results_nusc.json``): boxes in the global frame.

``{"meta": {use_camera, use_lidar, use_radar, use_map, use_external}, "results": {sample_token:
[{sample_token, translation [3], size [3] (w, l, h), rotation [4] (w, x, y, z), velocity [2],
detection_name, detection_score, attribute_name}, ...]}}`` with every sample of the evaluated split
present (an empty list when nothing is detected) and at most ``MAX_BOXES_PER_SAMPLE`` boxes each.
"""

from __future__ import annotations

import numpy as np

from visionpad.detection.classes import DETECTION_CLASSES, attribute_for
from visionpad.geometry.poses import rotmat_to_quat_np

MAX_BOXES_PER_SAMPLE = 500  # the devkit's limit
CAMERA_ONLY_META = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                    "use_external": False}


class SubmissionError(ValueError):
    pass


def boxes_to_global(det: dict, T_global_ref: np.ndarray, sample_token: str) -> list[dict]:
    """Decoded reference-frame boxes (numpy or torch fields of :func:`decode.decode`) -> submission
    records. ``T_global_ref`` [4, 4]: the reference ego pose (CAM_FRONT's ego pose of the sample)."""
    f = {k: np.asarray(v.detach().cpu() if hasattr(v, "detach") else v, np.float64) for k, v in det.items()}
    R, t = T_global_ref[:3, :3], T_global_ref[:3, 3]
    recs = []
    for k in range(min(len(f["score"]), MAX_BOXES_PER_SAMPLE)):
        name = DETECTION_CLASSES[int(f["label"][k])]
        c, s = np.cos(f["yaw"][k]), np.sin(f["yaw"][k])
        R_box = R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        v = (R @ np.r_[f["velocity"][k], 0.0])[:2]  # the ego frame's (vx, vy, 0) in the global frame
        recs.append({"sample_token": sample_token,
                     "translation": [float(x) for x in R @ f["center"][k] + t],
                     "size": [float(x) for x in f["size_wlh"][k]],
                     "rotation": [float(x) for x in rotmat_to_quat_np(R_box)],
                     "velocity": [float(x) for x in v],
                     "detection_name": name, "detection_score": float(f["score"][k]),
                     "attribute_name": attribute_for(name, float(v[0]), float(v[1]))})
    return recs


def make_submission(results: dict[str, list[dict]], meta: dict | None = None) -> dict:
    return {"meta": dict(meta or CAMERA_ONLY_META), "results": results}


def check_submission(sub: dict, expected_tokens, where: str = "submission") -> None:
    """Raise SubmissionError (one line) unless ``sub`` is a well-formed submission covering exactly
    ``expected_tokens``."""
    if not isinstance(sub, dict) or "results" not in sub or "meta" not in sub:
        raise SubmissionError(f"{where}: expected an object with 'meta' and 'results'")
    got, want = set(sub["results"]), set(expected_tokens)
    if got != want:
        missing, extra = sorted(want - got), sorted(got - want)
        raise SubmissionError(f"{where}: sample tokens differ from the split's: {len(missing)} missing "
                              f"(first {missing[:3]}), {len(extra)} not in the split (first {extra[:3]})")
    for tok, boxes in sub["results"].items():
        if len(boxes) > MAX_BOXES_PER_SAMPLE:
            raise SubmissionError(f"{where}: sample {tok} has {len(boxes)} boxes (at most {MAX_BOXES_PER_SAMPLE})")
        for b in boxes:
            if b.get("detection_name") not in DETECTION_CLASSES:
                raise SubmissionError(f"{where}: sample {tok}: detection_name {b.get('detection_name')!r} is not "
                                      f"one of {DETECTION_CLASSES}")
            if not all(np.isfinite(b[k]).all() for k in ("translation", "size", "rotation", "velocity")) or \
                    not np.isfinite(b["detection_score"]):
                raise SubmissionError(f"{where}: sample {tok}: a {b['detection_name']} box has a non-finite field")
