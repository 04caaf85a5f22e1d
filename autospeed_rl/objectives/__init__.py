"""TorchRL objectives: AutoSpeedLoss and its functional core (errors, composite cost, selection)."""

from autospeed_rl.objectives.autospeed_loss import AutoSpeedLoss
from autospeed_rl.objectives.selection import (
    ERROR_SPACES,
    chunk_errors,
    composite_cost,
    select_candidates,
)

__all__ = ["ERROR_SPACES", "AutoSpeedLoss", "chunk_errors", "composite_cost", "select_candidates"]
