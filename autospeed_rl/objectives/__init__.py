"""TorchRL objectives: AutoSpeedLoss, its schedule and functional core (cost, selection), and
the candidate oracle."""

from autospeed_rl.objectives.autospeed_loss import STAGES, AutoSpeedLoss
from autospeed_rl.objectives.oracle import (
    CandidateOracle,
    episode_moving_average,
    fit_oracle,
    oracle_candidate_errors,
)
from autospeed_rl.objectives.schedule import AutoSpeedSchedule
from autospeed_rl.objectives.score_cache import ScoreCache
from autospeed_rl.objectives.selection import composite_cost, select_candidates

__all__ = [
    "STAGES",
    "AutoSpeedLoss",
    "AutoSpeedSchedule",
    "CandidateOracle",
    "ScoreCache",
    "composite_cost",
    "episode_moving_average",
    "fit_oracle",
    "oracle_candidate_errors",
    "select_candidates",
]
