"""Research studies (what the method learns at this scale), apart from the performance benchmarks: the ablation,
where the depth error is, and whether the velocity loss sees motion. Run from the repository root as
``python -m benchmarks.studies.<name>``."""
