"""The CPU pre-training recipe of ``visionpad demo`` and of the experiments built on it (data efficiency, the
ablations): cpu-tiny, no backbone-input masking, the released code's loss weights (RESULTS: the demo's recipe)."""

DEMO_LOSS_PRESET = "released-code"
DEMO_RECIPE = ("mask_ratio=0",)
