"""Batch samples: every tensor field gains a leading B; strings become lists; nested dicts recurse.

Variable-length fields (``lidar_points``, ``boxes``) stay lists of per-sample values.
"""

from __future__ import annotations

import torch

VARIABLE_LENGTH = {"lidar_points", "boxes"}


def collate(samples: list[dict]) -> dict:
    out = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        if k in VARIABLE_LENGTH:
            out[k] = vals
        elif isinstance(vals[0], torch.Tensor):
            out[k] = torch.stack(vals)
        elif isinstance(vals[0], dict):
            out[k] = {kk: collate([v[kk] for v in vals]) if isinstance(vals[0][kk], dict) else
                      (torch.stack([v[kk] for v in vals]) if isinstance(vals[0][kk], torch.Tensor) else [v[kk] for v in vals])
                      for kk in vals[0]}
        else:
            out[k] = vals
    return out
