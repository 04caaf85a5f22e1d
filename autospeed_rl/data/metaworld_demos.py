"""Meta-World demonstrations from the scripted experts, at full speed or human-paced, on disk.

Human teleoperators are slow and uneven, and slowest near contact; AutoSpeed's promise is to
learn from such demonstrations where speeding up is safe. The human-paced mode emulates them
by scaling the arm displacement of each expert step by a pace in ``[pace_min, 1]``, executed
in the simulator so that the observations stay consistent (the expert, closed loop, simply
takes more steps); the gripper command is not slowed. Pace models:

- ``"none"``: pace 1 (the expert as it is);
- ``"random"``: a smooth random pace, ``pace_min + (1 - pace_min) s(t)`` with ``s`` a sum of
  two slow sinusoids of random period (40 to 120 steps) and phase;
- ``"contact"``: the pace drops to ``pace_min`` as the hand comes within ``contact_radius``
  of the object or the goal (linearly from ``free_radius``), times a smooth random
  variation in ``[0.8, 1]``.

Each step records its stage, ``1`` near contact (hand within ``free_radius`` of the object
or goal) and ``0`` in free motion, so that the ratios a policy predicts can be scored
against it. ``oversample`` > 1 resamples each demonstration that many times as finely
(:func:`~autospeed_rl.data.oversample`); a policy trained on it needs an env stepping at that
rate, which ``MetaWorldEnv`` (80 Hz) is not, so evaluation refuses such data.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from autospeed_rl.data.scripted import collect_successes
from autospeed_rl.data.storage import delta_dims_of, settings_match, write_demonstrations

__all__ = [
    "DemoSettings",
    "HumanPace",
    "collect_metaworld",
    "contact_stage",
]

PACE_MODELS = ("none", "random", "contact")
#: Meta-World's action: an xyz hand displacement (delta dims) and the gripper (absolute).
METAWORLD_ACTION_KINDS = ["delta", "delta", "delta", "absolute"]
METAWORLD_DELTA_DIMS = delta_dims_of(METAWORLD_ACTION_KINDS)
# Where the state observation keeps the hand, the (first) object and the goal.
_HAND, _OBJECT, _GOAL = slice(0, 3), slice(4, 7), slice(36, 39)


@dataclass(frozen=True)
class DemoSettings:
    """Everything that determines a demonstration set (a rerun with equal settings reuses it)."""

    tasks: tuple[str, ...]
    num_demos: int
    pace_model: str = "none"
    pace_min: float = 1.0
    seed: int = 0
    max_steps: int = 500
    contact_radius: float = 0.02
    free_radius: float = 0.10
    oversample: int = 1

    def __post_init__(self) -> None:
        if self.pace_model not in PACE_MODELS:
            raise ValueError(f"pace_model must be one of {PACE_MODELS}, got {self.pace_model!r}.")
        if not 0 < self.pace_min <= 1:
            raise ValueError(f"pace_min must lie in (0, 1], got {self.pace_min}.")
        if self.num_demos < 1 or not self.tasks:
            raise ValueError("need at least one task and one demonstration per task.")
        if not 0 <= self.contact_radius < self.free_radius:
            raise ValueError("need 0 <= contact_radius < free_radius.")
        if int(self.oversample) != self.oversample or self.oversample < 1:
            raise ValueError(f"oversample must be an integer >= 1, got {self.oversample}.")

    def to_dict(self) -> dict:
        """The settings as recorded in meta.json."""
        return {**asdict(self), "tasks": list(self.tasks)}

    @classmethod
    def from_config(cls, cfg) -> DemoSettings:
        """The settings of a recipe config (``env.tasks``, ``data.*``, ``seed``)."""
        return cls(
            tasks=tuple(cfg.env.tasks),
            num_demos=cfg.data.num_demos,
            pace_model=cfg.data.pace_model,
            pace_min=cfg.data.pace_min,
            seed=cfg.seed,
            max_steps=cfg.data.max_steps,
            oversample=OmegaConf.select(cfg, "data.oversample", default=1),
        )


def contact_distance(observation: np.ndarray | torch.Tensor):
    """``[...]``: the hand's distance to the nearer of the object and the goal."""
    lib = torch if torch.is_tensor(observation) else np
    hand = observation[..., _HAND]
    to_object = lib.linalg.norm(hand - observation[..., _OBJECT], axis=-1)
    to_goal = lib.linalg.norm(hand - observation[..., _GOAL], axis=-1)
    return lib.minimum(to_object, to_goal)


def contact_stage(observation: np.ndarray | torch.Tensor, free_radius: float = 0.10):
    """``[...]`` stage of Meta-World states ``[..., 39]``: 1 near contact, 0 in free motion."""
    return (contact_distance(observation) < free_radius) * 1


class HumanPace:
    """The pace and stage of each step of one episode (see the module docstring)."""

    def __init__(self, settings: DemoSettings, rng: np.random.Generator) -> None:
        self.settings = settings
        self.periods = rng.uniform(40, 120, size=2)
        self.phases = rng.uniform(0, 2 * math.pi, size=2)

    def smooth(self, step: int) -> float:
        """A smooth random signal in ``[0, 1]``."""
        waves = np.sin(2 * math.pi * step / self.periods + self.phases)
        return float(0.5 + 0.25 * waves.sum())

    def __call__(self, observation: np.ndarray, step: int) -> tuple[float, int]:
        s = self.settings
        distance = float(contact_distance(observation))
        stage = int(contact_stage(observation, s.free_radius))
        if s.pace_model == "none":
            return 1.0, stage
        if s.pace_model == "random":
            return s.pace_min + (1 - s.pace_min) * self.smooth(step), stage
        closeness = (distance - s.contact_radius) / (s.free_radius - s.contact_radius)
        variation = 0.8 + 0.2 * self.smooth(step)
        return s.pace_min + (1 - s.pace_min) * float(np.clip(closeness, 0, 1)) * variation, stage


def collect_metaworld(
    settings: DemoSettings, out_dir: str | Path, *, progress: bool = True
) -> Path:
    """Collects ``num_demos`` successful demonstrations per task into ``out_dir``.

    ``out_dir/buffer`` is a replay buffer on disk (``LazyMemmapStorage``), one row per step:
    ``observation`` [39], ``action`` [4] (what was executed), ``task`` [1], ``episode``,
    ``step``, ``stage``, ``pace``, ``("next", "done")`` [1] (True on each episode's last step)
    and ``("next", "success")``. ``out_dir/meta.json`` holds the settings, ``attempts`` and
    ``successes`` per task, the action kinds (xyz delta, gripper absolute), the action
    bounds and the counts. Only successful episodes are kept; a task whose expert cannot
    reach ``num_demos`` successes in ``3 num_demos`` attempts is an error. Everything is
    written to a temporary folder first and moved into place at the end, so an interrupted
    run leaves nothing half-written; a rerun with the same settings returns the existing data.
    """
    from metaworld.policies import ENV_POLICY_MAP

    from autospeed_rl.envs.metaworld import MetaWorldEnv

    out_dir = Path(out_dir)
    if settings_match(out_dir, settings.to_dict()):
        return out_dir
    unknown = [task for task in settings.tasks if task not in ENV_POLICY_MAP]
    if unknown:
        raise ValueError(f"no scripted expert for task {unknown[0]!r} in metaworld.policies.")

    def make_recorder(task_id: int, task: str):
        env = MetaWorldEnv(task, task_id=task_id, max_steps=settings.max_steps)
        expert = ENV_POLICY_MAP[task]()
        return lambda seed: _run_episode(env, expert, settings, seed)

    data, counts = collect_successes(
        settings, make_recorder, delta_dims=METAWORLD_DELTA_DIMS, progress=progress
    )
    meta = {
        "source": "metaworld",
        "settings": settings.to_dict(),
        **counts,
        "tasks": list(settings.tasks),
        "action_kinds": METAWORLD_ACTION_KINDS,
        "action_low": [-1.0] * 4,
        "action_high": [1.0] * 4,
        "fps": 80 * settings.oversample,
        "oversample": settings.oversample,
    }
    return write_demonstrations(data, meta, out_dir)


def _run_episode(env, expert, settings: DemoSettings, seed: int) -> TensorDict | None:
    """One expert episode at the human pace; None if it does not succeed."""
    pace = HumanPace(settings, np.random.default_rng(seed))
    env.set_seed(seed)
    td = env.reset()
    columns = {"observation": [], "action": [], "stage": [], "pace": []}
    for step in range(settings.max_steps):
        observation = td["observation"].numpy().astype(np.float64)
        # The experts' gains overshoot [-1, 1], which Meta-World clips: clip first (what the
        # arm would do), then slow the displacement down, or the pace would often be lost.
        action = np.clip(np.asarray(expert.get_action(observation), dtype=np.float64), -1, 1)
        speed, stage = pace(observation, step)
        action[:3] *= speed
        td["action"] = torch.as_tensor(action, dtype=torch.float32)
        td = env.step(td)
        for key, value in zip(columns, (observation, action, stage, speed), strict=True):
            columns[key].append(value)
        if td["next", "success"].item():
            length = step + 1
            done = torch.zeros(length, 1, dtype=torch.bool)
            done[-1] = True
            return TensorDict(
                {
                    "observation": torch.as_tensor(np.stack(columns["observation"])).float(),
                    "action": torch.as_tensor(np.stack(columns["action"])).float(),
                    "task": torch.full((length, 1), env.task_id),
                    "step": torch.arange(length),
                    "stage": torch.as_tensor(columns["stage"]),
                    "pace": torch.as_tensor(columns["pace"]).float(),
                    ("next", "done"): done,
                    ("next", "success"): done.clone(),
                },
                batch_size=[length],
            )
        if td["next", "done"].item():
            return None
        td = td["next"]
    return None
