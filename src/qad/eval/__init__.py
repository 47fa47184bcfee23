"""Evaluation: navigation metrics (``metrics``), the submission evaluator (``evaluator``), greedy rollouts of a
split (``rollouts``), model-free baseline agents (``baselines``), efficiency (``efficiency``) and paired comparisons
(``compare``). Import the submodules directly. Below ``qad.train``: training validates with ``rollouts``."""
