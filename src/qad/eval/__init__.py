"""Evaluation: navigation metrics (``metrics``), the submission evaluator (``evaluator``) and
model-free baseline agents (``baselines``). Import the submodules directly."""
