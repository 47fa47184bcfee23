"""A batched, simulator-free navigation environment over connectivity graphs, and its experts."""

from .env import AgentState, CandidateObs, NavEnv, Observation
from .expert import ExpertPolicy, ndtw_expert_action, nearest_goal_distance, spl_expert_action, teacher_path_action

__all__ = [
    "AgentState",
    "CandidateObs",
    "NavEnv",
    "Observation",
    "ExpertPolicy",
    "ndtw_expert_action",
    "nearest_goal_distance",
    "spl_expert_action",
    "teacher_path_action",
]
