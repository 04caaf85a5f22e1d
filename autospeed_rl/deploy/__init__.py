"""Running a trained policy on a robot: a control loop that keeps its rate while chunks are
predicted."""

from autospeed_rl.deploy.predictors import SimulatedLatency, ThreadedPredictor
from autospeed_rl.deploy.robot import EnvRobot, LoopReport, Robot, control_loop, runner_policy
from autospeed_rl.deploy.runner import ChunkRunner

__all__ = [
    "ChunkRunner",
    "EnvRobot",
    "LoopReport",
    "Robot",
    "SimulatedLatency",
    "ThreadedPredictor",
    "control_loop",
    "runner_policy",
]
