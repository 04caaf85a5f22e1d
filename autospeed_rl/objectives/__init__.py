"""TorchRL objectives: AutoSpeedLoss, its schedule and functional core (errors, cost, selection)."""

from autospeed_rl.objectives.autospeed_loss import STAGES, AutoSpeedLoss
from autospeed_rl.objectives.schedule import AutoSpeedSchedule
from autospeed_rl.objectives.selection import (
    ERROR_SPACES,
    chunk_errors,
    composite_cost,
    select_candidates,
)

__all__ = [
    "ERROR_SPACES",
    "STAGES",
    "AutoSpeedLoss",
    "AutoSpeedSchedule",
    "chunk_errors",
    "composite_cost",
    "select_candidates",
]
