"""The CPU pre-training recipe of ``visionpad demo`` and of the experiments built on it (data efficiency, the
ablations): cpu-tiny with the ``measured`` recipe (``visionpad.config.RECIPES``: the released code's loss weights, no
backbone-input masking; RESULTS: the demo's recipe)."""

from visionpad.config import recipe

DEMO_LOSS_PRESET, DEMO_RECIPE = recipe("measured")
