"""The experiment's options and its arms."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ExperimentOptions:
    out: str = "runs/data_efficiency"
    task: str = "detection"           # a downstream task of the registry (train.tasks)
    scenes: int = 24                  # 6 val + 18 train: 10 % of the train scenes is 2 scenes
    seconds: float = 4.0
    width: int = 160
    height: int = 90
    world_seed: int = 0
    pretrain_steps: int = 800
    fractions: tuple = (0.1, 0.25, 0.5, 1.0)
    seeds: tuple = (0, 1, 2)
    schedule: str = "epochs"          # epochs | steps | converge (SCHEDULES)
    epochs: int = 3                   # schedule=epochs: passes over each fraction's labelled scenes
    steps: int = 150                  # schedule=steps: optimizer steps of every fine-tune
    converge_steps: int = 1500        # schedule=converge: the long fixed budget (cosine over it) ...
    converge_eval_every: int = 100    # ... validated every N steps on the held-out train scenes ...
    converge_patience: int = 5        # ... stopped after this many validations without a better one
    holdout_scenes: int = 2           # schedule=converge: train scenes held out of every fine-tune for selection
    workers: int = 2
    finetune_overrides: tuple = ("bev_rot_deg=10", "bev_flip=true")   # config key=value of every fine-tune
    arms: tuple = ("gs", "scratch")   # encoders fine-tuned (ARMS): gs = VisionPAD pre-training (Gaussian
                                      # splatting), volume = the UniPAD-style volume-rendering pre-training
                                      # (decoder=volume, same steps and losses), scratch = no pre-training
    pretrain_scenes: tuple = ()       # unlabelled pre-training worlds of these sizes, disjoint from the labelled
                                      # world (its generator's later scenes), each an arm fine-tuned like the others
    pretrain_steps_per_scene: float = 0.0  # their budget rule: steps = this x scenes; 0 = the labelled world's own
                                      # rate, pretrain_steps over its train scenes (800 / 18 = 44.4 a scene)
    budget_scenes: int = 0            # the budget axis at fixed data: the pre-training world of this many scenes ...
    budget_steps: tuple = ()          # ... pre-trained for each of these step counts
    shards: str = ""                  # a shard folder of the user's ("" = the synthetic world): its splits, its labels
    train_split: str = ""             # the split the fine-tunes draw their label fractions (and held-out scenes) from
                                      # ("" = the shards' train split, "all" = every scene)
    eval_split: str = ""              # the split every fine-tune is scored on ("" = the shards' val split)
    arm_specs: tuple = ()             # (name, source) encoders the user names: a pre-training checkpoint, an export,
                                      # or "backbone_init=FILE" (an ImageNet start); each fine-tuned beside scratch
    pretrain_shards: tuple = ()       # pre-train the arm PRETRAIN_ARM on this shard folder first (recipe below)
    pretrain_recipe: str = "measured"  # the pre-training recipe of the gs / volume / unlabelled / PRETRAIN_ARM arms
    pretrain_preset: str = "cpu-tiny"  # ... and its size preset
    threads: int = 0                  # torch threads of every fine-tune (config key threads; 0 = the machine's rule)

    @property
    def converge(self) -> bool:
        return self.schedule == "converge"

    @property
    def suffix(self) -> str:
        """converged runs live beside the short-budget ones (same world, same pre-training)"""
        return "_converge" if self.converge else ""


SCHEDULES = ("epochs", "steps", "converge")
PRETRAIN_ARM = "pt"  # the arm that --pretrain-shards pre-trains
# arm -> the ``init`` name its runs carry (gs keeps "pretrained": the runs of earlier experiments stay valid)
ARMS = {"gs": "pretrained", "volume": "volume", "scratch": "scratch"}
ARM_LABEL = {"pretrained": "gs (VisionPAD pre-training)", "volume": "volume (UniPAD-style pre-training)",
             "scratch": "scratch"}


UNLABELLED_PREFIX = "u"


def unlabelled_init(scenes: int, steps: int) -> str:
    """The init name of the encoder pre-trained ``steps`` steps on an unlabelled world of ``scenes`` scenes."""
    return f"{UNLABELLED_PREFIX}{scenes}-{steps}"


def parse_unlabelled(init: str) -> tuple[int, int] | None:
    """(scenes, steps) of an unlabelled arm's init name, None for the other arms."""
    if init in ARM_LABEL or not init.startswith(UNLABELLED_PREFIX):
        return None
    scenes, _, steps = init[len(UNLABELLED_PREFIX):].partition("-")
    return (int(scenes), int(steps)) if scenes.isdigit() and steps.isdigit() else None


def arm_label(init: str) -> str:
    """What the tables call an arm: the built-in ones by their method, the unlabelled ones by world and steps, a
    user's arm by its name."""
    if init in ARM_LABEL:
        return ARM_LABEL[init]
    u = parse_unlabelled(init)
    return init if u is None else f"gs on {u[0]} unlabelled scenes ({u[1]} steps)"


def arm_order(init: str) -> tuple:
    """The arms in the tables: gs, volume, scratch, the unlabelled ones by scenes and steps, then a user's by name."""
    if init in ARM_LABEL:
        return (list(ARM_LABEL).index(init), 0, 0, "")
    u = parse_unlabelled(init)
    return (len(ARM_LABEL), *u, "") if u is not None else (len(ARM_LABEL) + 1, 0, 0, init)


def schedule_values(opt: ExperimentOptions) -> dict:
    """The config values of every fine-tune's schedule under ``opt.schedule``."""
    from .convergence import converge_values

    if opt.schedule == "epochs":
        return {"epochs": opt.epochs}
    if opt.schedule == "steps":
        return {"max_steps": opt.steps, "schedule_steps": opt.steps}
    return converge_values(opt.converge_steps, opt.converge_eval_every, opt.converge_patience, opt.holdout_scenes)
