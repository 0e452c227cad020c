"""The fields of a dataroot's tables that prep reads, with the type each must have: a table from someone else may
hold any JSON in any field, and a wrong type would otherwise surface as a traceback deep in the scan.

The scan reads the records as they are (nothing is spent on a clean dataroot); when it fails on a value of the
wrong type, :func:`first_bad_field` finds the record and field to name in the one-line error."""

from __future__ import annotations

import math


def _str(v):
    return isinstance(v, str)


def _num(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _int(v):
    return isinstance(v, int) and not isinstance(v, bool)


def _vec(n):
    return lambda v: isinstance(v, list) and len(v) == n and all(_num(x) for x in v)


def _strs(v):
    return isinstance(v, list) and all(isinstance(x, str) for x in v)


def _intrinsic(v):  # a camera's 3 x 3 matrix, or [] for a lidar or radar
    return isinstance(v, list) and (not v or (len(v) == 3 and all(_vec(3)(r) for r in v)))


# table -> field -> (check, what it must be)
FIELDS = {
    "scene": {"token": (_str, "a string"), "name": (_str, "a string"), "log_token": (_str, "a string")},
    "sample": {"token": (_str, "a string"), "scene_token": (_str, "a string"), "timestamp": (_num, "a number"),
               "prev": (_str, "a string"), "next": (_str, "a string")},
    "sample_data": {"token": (_str, "a string"), "sample_token": (_str, "a string"), "filename": (_str, "a string"),
                    "ego_pose_token": (_str, "a string"), "calibrated_sensor_token": (_str, "a string"),
                    "timestamp": (_num, "a number"), "is_key_frame": (lambda v: isinstance(v, bool), "true or false"),
                    "prev": (_str, "a string"), "next": (_str, "a string")},
    "calibrated_sensor": {"token": (_str, "a string"), "sensor_token": (_str, "a string"),
                          "translation": (_vec(3), "3 numbers"), "rotation": (_vec(4), "4 numbers (w, x, y, z)"),
                          "camera_intrinsic": (_intrinsic, "a 3 x 3 matrix or []")},
    "ego_pose": {"token": (_str, "a string"), "translation": (_vec(3), "3 numbers"),
                 "rotation": (_vec(4), "4 numbers (w, x, y, z)"), "timestamp": (_num, "a number")},
    "log": {"token": (_str, "a string"), "location": (_str, "a string")},
    "sensor": {"token": (_str, "a string"), "channel": (_str, "a string"), "modality": (_str, "a string")},
    "sample_annotation": {"token": (_str, "a string"), "sample_token": (_str, "a string"),
                          "instance_token": (_str, "a string"), "translation": (_vec(3), "3 numbers"),
                          "size": (_vec(3), "3 numbers"), "rotation": (_vec(4), "4 numbers (w, x, y, z)"),
                          "attribute_tokens": (_strs, "a list of strings"), "num_lidar_pts": (_int, "an integer")},
    "instance": {"token": (_str, "a string"), "category_token": (_str, "a string")},
    "category": {"token": (_str, "a string"), "name": (_str, "a string")},
    "attribute": {"token": (_str, "a string"), "name": (_str, "a string")},
}


def first_bad_field(nusc) -> str | None:
    """"<version>/<table>.json: record N (token T): field F is V, expected ..." for the first record of the devkit's
    tables whose field prep reads has another type; None when every one is as expected."""
    for table, fields in FIELDS.items():
        for i, rec in enumerate(getattr(nusc, table, []) or []):
            if not isinstance(rec, dict):
                return f"{nusc.version}/{table}.json: record {i} is {type(rec).__name__}, expected an object"
            for k, (ok, what) in fields.items():
                if k in rec and not ok(rec[k]):
                    tok = rec.get("token")
                    return (f"{nusc.version}/{table}.json: record {i}"
                            + (f" ({tok!r:.40})" if isinstance(tok, str) else "")
                            + f": field {k!r} is {rec[k]!r:.60}, expected {what}")
    return None
