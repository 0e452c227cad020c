"""ImageNet (or any other) ConvNeXt weights for the backbone (config ``backbone_init=FILE``).

Released ConvNeXt checkpoints name the same tensors four ways; each is detected from its keys and mapped to ours
(timm's names, ``visionpad.model.backbone``):

=============  ==============================================  =================================================
naming         stem / downsampling                             block j of stage i
=============  ==============================================  =================================================
timm           ``stem.0``, ``stem.1``, ``stages.i.downsample``  ``stages.i.blocks.j.{conv_dw,norm,mlp.fc1,mlp.fc2}``
facebook       ``downsample_layers.0.{0,1}``, ``..i.{0,1}``     ``stages.i.j.{dwconv,norm,pwconv1,pwconv2}``
mmpretrain     as facebook, under ``backbone.``                 ``stages.i.j.{depthwise_conv,norm,pointwise_conv1/2}``
=============  ==============================================  =================================================

Layer scale is ``gamma`` in all three. SparK's released ConvNeXt weights come in timm style and in "official"
(facebook) style (UniPAD starts from ``convnextS_1kpretrained_official_style.pth``); its pre-training checkpoints
carry the prefix ``sparse_encoder.sp_cnn.``. Wrappers (``model``, ``state_dict``, ``module``) and the prefixes
``module.``, ``backbone.``, ``encoder.``, ``sparse_encoder.sp_cnn.`` are removed first. The classifier and the final
norm (``head.*``, ``norm.*``, ``norm_pre.*``, mmpretrain's ``norm{i}.*`` output norms) are not part of our backbone and
are reported as ignored. A load that leaves less than MIN_LOADED_FRACTION of the backbone's values from the file is
refused (a silent non-strict load of mismatched names is the classic failure: it trains a random backbone).

Hand-written: timm's ``checkpoint_filter_fn`` does the facebook -> timm mapping but timm does not import beside this
torch build, and no library maps the mmpretrain or SparK names.
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch

from visionpad.io_utils import TORCH_LOAD_ERRORS, check_torch_archive

NAMINGS = ("timm", "facebook", "mmpretrain")
WRAPPERS = ("state_dict", "model", "module", "model_state")
PREFIXES = ("module.", "sparse_encoder.sp_cnn.", "backbone.", "encoder.")
IGNORED = re.compile(r"^(head\.|norm\.|norm_pre\.|norm\d+\.|fc_norm\.)")  # classifier / output norms
MIN_LOADED_FRACTION = 0.9  # of the backbone's values: below it the load is refused as "mostly random"
MAX_FILE_BYTES = 2 * 2**30  # ConvNeXt-XL is ~1.4 GB in fp32; a file claiming more is not a ConvNeXt backbone


class BackboneInitError(ValueError):
    pass


@dataclass
class InitReport:
    path: str
    naming: str
    loaded: list = field(default_factory=list)       # our names set from the file
    missing: list = field(default_factory=list)      # our names the file lacks (kept at their initial values)
    unexpected: list = field(default_factory=list)   # the file's names (mapped) that we have no place for
    mismatched: list = field(default_factory=list)   # (name, file shape, our shape)
    ignored: list = field(default_factory=list)      # classifier and output norms
    loaded_fraction: float = 0.0

    def line(self) -> str:
        return (f"backbone_init {self.path} ({self.naming} names): {len(self.loaded)} tensors loaded "
                f"({100 * self.loaded_fraction:.1f} % of the backbone's values), {len(self.missing)} missing, "
                f"{len(self.unexpected)} unexpected, {len(self.mismatched)} of another shape, {len(self.ignored)} "
                "ignored (classifier / output norms)")

    def as_dict(self) -> dict:
        return {"path": self.path, "naming": self.naming, "loaded": len(self.loaded),
                "loaded_fraction": self.loaded_fraction, "missing": self.missing, "unexpected": self.unexpected,
                "mismatched": [list(m) for m in self.mismatched], "ignored": len(self.ignored)}


def read_state_dict(path) -> dict:
    """The tensors of a checkpoint file (``torch.load`` with ``weights_only``: a file from elsewhere runs no code),
    unwrapped and with the known prefixes removed."""
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError as e:
        raise BackboneInitError(f"backbone_init: cannot read {path} ({e.strerror})") from None
    if size > MAX_FILE_BYTES:
        raise BackboneInitError(f"backbone_init: {path} is {size / 2**30:.1f} GiB, more than a ConvNeXt backbone "
                                f"({MAX_FILE_BYTES / 2**30:.0f} GiB at most)")
    data = p.read_bytes()
    try:
        check_torch_archive(data, f"backbone_init: {path}", MAX_FILE_BYTES)
    except ValueError as e:
        raise BackboneInitError(str(e)) from None
    try:
        obj = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except TORCH_LOAD_ERRORS as e:
        raise BackboneInitError(f"backbone_init: {path} is not a torch checkpoint of tensors and plain data "
                                f"({str(e).splitlines()[0][:160] if str(e) else type(e).__name__})") from None
    for _ in range(3):
        if isinstance(obj, dict) and not any(isinstance(v, torch.Tensor) for v in obj.values()):
            inner = next((obj[k] for k in WRAPPERS if isinstance(obj.get(k), dict)), None)
            if inner is None:
                break
            obj = inner
    if not isinstance(obj, dict) or not any(isinstance(v, torch.Tensor) for v in obj.values()):
        raise BackboneInitError(f"backbone_init: {path} holds no state dict (a dict of tensors, or one under "
                                f"{', '.join(WRAPPERS)})")
    out = {}
    for k, v in obj.items():
        if not isinstance(v, torch.Tensor):
            continue
        for pre in PREFIXES:
            if k.startswith(pre):
                k = k[len(pre):]
        out[k] = v
    return out


def detect_naming(keys) -> str:
    keys = list(keys)
    if any(k.startswith("stages.0.blocks.") for k in keys):
        return "timm"
    if any(re.match(r"stages\.\d+\.\d+\.depthwise_conv\.", k) for k in keys):
        return "mmpretrain"
    if any(re.match(r"stages\.\d+\.\d+\.dwconv\.", k) for k in keys):
        return "facebook"
    raise BackboneInitError("backbone_init: the file's tensor names are none of the ConvNeXt namings (timm, "
                            f"facebook, mmpretrain); first names: {', '.join(keys[:4])}")


_BLOCK_PARTS = {"facebook": {"dwconv": "conv_dw", "pwconv1": "mlp.fc1", "pwconv2": "mlp.fc2"},
                "mmpretrain": {"depthwise_conv": "conv_dw", "pointwise_conv1": "mlp.fc1",
                               "pointwise_conv2": "mlp.fc2"}}


def to_timm_name(name: str, naming: str) -> str:
    """A tensor name of ``naming`` as timm (and our backbone) names it."""
    if naming == "timm":
        return name
    m = re.match(r"downsample_layers\.(\d+)\.(\d+)\.(.*)$", name)
    if m:
        i, j, rest = m.groups()
        return f"stem.{j}.{rest}" if i == "0" else f"stages.{i}.downsample.{j}.{rest}"
    m = re.match(r"stages\.(\d+)\.(\d+)\.([a-z_0-9]+)(.*)$", name)
    if m:
        i, j, part, rest = m.groups()
        return f"stages.{i}.blocks.{j}.{_BLOCK_PARTS[naming].get(part, part)}{rest}"
    return name


def load_backbone(backbone: torch.nn.Module, path) -> InitReport:
    """Set ``backbone``'s tensors from the ConvNeXt checkpoint ``path`` (any of :data:`NAMINGS`); BackboneInitError
    when less than MIN_LOADED_FRACTION of its values would come from the file."""
    theirs = read_state_dict(path)
    naming = detect_naming(theirs)
    ours = backbone.state_dict()
    rep = InitReport(str(path), naming)
    new = {}
    for k, v in theirs.items():
        if IGNORED.match(k):
            rep.ignored.append(k)
            continue
        name = to_timm_name(k, naming)
        if name not in ours:
            rep.unexpected.append(k)
            continue
        if v.dim() == 4 and v.shape[2:] == (1, 1) and ours[name].dim() == 2:
            v = v.flatten(1)  # mmpretrain's 1x1-conv pointwise layers (linear_pw_conv=False) are our Linear
        if tuple(v.shape) != tuple(ours[name].shape):
            rep.mismatched.append((name, tuple(v.shape), tuple(ours[name].shape)))
            continue
        new[name] = v.to(ours[name].dtype)
    rep.loaded = sorted(new)
    rep.missing = sorted(set(ours) - set(new))
    total = sum(t.numel() for t in ours.values())
    rep.loaded_fraction = sum(new[k].numel() for k in new) / max(total, 1)
    if rep.loaded_fraction < MIN_LOADED_FRACTION:
        why = (f"{len(rep.mismatched)} of another shape (first {rep.mismatched[0][0]}: file {rep.mismatched[0][1]}, "
               f"backbone {rep.mismatched[0][2]}; do backbone_depths / backbone_dims match the checkpoint?)"
               if rep.mismatched else f"{len(rep.missing)} missing (first {rep.missing[0] if rep.missing else '-'})")
        raise BackboneInitError(f"backbone_init: {path} ({naming} names) would set only "
                                f"{100 * rep.loaded_fraction:.1f} % of the backbone's values (at least "
                                f"{100 * MIN_LOADED_FRACTION:.0f} % needed): {why}")
    backbone.load_state_dict(new, strict=False)
    return rep
