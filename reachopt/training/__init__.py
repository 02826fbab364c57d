"""Verification-in-the-loop training: loss terms, named experiments, checkpoints, run directories, the trainer.

Modules: [losses][reachopt.training.losses], [experiments][reachopt.training.experiments],
[checkpoint][reachopt.training.checkpoint], [files][reachopt.training.files] (atomic writes of a run's files),
[runs][reachopt.training.runs] (the run-directory contract and
[load_run][reachopt.training.runs.load_run]), [train][reachopt.training.train] (Algorithm 1),
[baselines][reachopt.training.baselines] (the numerical-gradient comparison).
"""
