"""The data-efficiency experiment (the paper's Table 5 protocol) as one resumable command, for any downstream task
of the registry (``task``: detection, occupancy, map).

1. A ``v1.0-trainval`` synthetic world with all ten detection classes and its map expansion (val scenes follow the
   devkit's val split) and, for occupancy, its Occ3D labels, prepared into shards (:mod:`.world`).
2. Pre-training once per pre-trained arm on every train scene (no labels), cpu-tiny (:mod:`.runner`).
3. Fine-tuning at each label fraction from each arm's encoder and from scratch (the same seeded initialisation
   otherwise), for every seed, with the same schedule policy for every run (:mod:`.options`): ``epochs`` = the same
   number of passes over each fraction's scenes (the paper's protocol), ``steps`` = the same number of optimizer
   steps, ``converge`` = a long budget with the checkpoint chosen on held-out train scenes (:mod:`.convergence`).
4. On the val scenes: the task's own evaluation (its result keys), and each encoder's rendered depth vs an
   untrained one's; tables and verdicts (:mod:`.statistics`), plots (:mod:`.plots`), OUT/report.md (:mod:`.report`).

Every finished piece is kept in OUT (world, shards, runs, per-run metrics JSON): re-running the command continues
where it stopped. Writes OUT/report.md, OUT/results.json and OUT/<metric>_vs_labels.png.
"""

from .convergence import converge_record, converge_values, flattened, validation_curve
from .options import ARM_LABEL, ARMS, SCHEDULES, ExperimentOptions
from .runner import run_experiment
from .statistics import class_table, summarise, table, verdicts

__all__ = ["ARMS", "ARM_LABEL", "ExperimentOptions", "SCHEDULES", "class_table", "converge_record", "converge_values",
           "flattened", "run_experiment", "summarise", "table", "validation_curve", "verdicts"]
