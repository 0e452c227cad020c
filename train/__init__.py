"""Training loops, checkpoints, evaluation, render export and the demo (I/O lives here, not in the math)."""
