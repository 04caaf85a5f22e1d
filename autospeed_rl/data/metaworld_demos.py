"""Meta-World demonstrations from the scripted experts, at full speed or human-paced, on disk.

Human teleoperators are slow and uneven, and slowest near contact; AutoSpeed's promise is to
learn from such demonstrations where speeding up is safe. The human-paced modes emulate them
by scaling the arm displacement of each expert step by a pace, executed in the simulator so
that the observations stay consistent (the expert, closed loop, simply takes more steps); the
gripper command is not slowed but in the ``"human"`` model. ``s(t)`` below is a smooth random
signal in ``[0, 1]`` (a sum of two slow sinusoids of random period, 40 to 120 steps, and
phase) and ``c`` the closeness to contact: 0 beyond ``free_radius`` of the object or the
goal, rising linearly to 1 at ``contact_radius``. Pace models:

- ``"none"``: pace 1 (the expert as it is). The scripted experts saturate the ``[-1, 1]``
  bound in free motion, so no faster demonstration exists there;
- ``"random"``: ``pace_min + (1 - pace_min) s(t)``;
- ``"contact"``: ``pace_min + (1 - pace_min)(1 - c)(0.8 + 0.2 s(t))``: a deterministic
  slow-down near contact;
- ``"human"`` (make demo's default), what a teleoperator does:

  - in free motion, a *cruise pace* ``v`` drawn per episode in ``cruise_range`` (0.35 to
    0.55 of the expert's step): an operator moves well below the robot's limit, steadily
    (``v (0.9 + 0.2 s(t))``), and operators differ;
  - near contact, slower and uneven: the pace slides to ``pace_min`` (0.15) times a jitter
    ``u`` drawn each step in ``jitter_range`` (0.5 to 1.5), ``pace = (1 - c) v (0.9 + 0.2
    s(t)) + c pace_min u``;
  - *hesitations* near contact: a pause of 2 to 6 steps (no arm motion) starts with
    probability ``pause_rate`` per step, where an operator stops to look;
  - *corrective motions* near contact: with probability ``correction_rate`` per step the
    hand drifts by ``correction`` (in action units, 0.1 = 1 mm) in a random direction,
    which the closed-loop expert then corrects: the small, unpredictable motions of fine
    positioning;
  - the gripper at the same pace: its command follows the expert's with a first-order lag,
    ``g_t = g_{t-1} + gripper_rate pace (e_t - g_{t-1})`` (held in a pause; ``gripper_rate``
    0.1: the fingers close over about ten steps at full speed). The experts time the
    gripper for their own full-speed arm: push-v3's starts closing 10 cm above the puck,
    and with a slowed arm and a full-speed gripper it closes on top of it.

  So the demonstrations are slow and steady where speeding up is safe, and slow and
  unpredictable where precision matters: the property AutoSpeed's composite cost reads
  (a future that stays predictable over a longer horizon can be executed faster).

Each step records its stage, ``1`` near contact (hand within ``free_radius`` of the object
or goal) and ``0`` in free motion, its pace and whether it is a pause, so that the ratios
and speeds a policy executes can be scored against them. An object lifted more than
``lift_height`` (1 cm) above where it rested at step 1 is being carried: the hand holds it,
so its neighbourhood no longer marks contact (the goal's still does), and the carry is
transport at the cruise pace, as an operator carries a part between the grasp and the place.
(Without this rule peg-insert-side's whole carry ran at the contact pace and its expert ran
out of Meta-World's 500 steps; step 1, not the reset, gives the resting height because
Meta-World's reset observation is stale for some tasks.) ``oversample`` > 1 resamples each
demonstration that many times as finely (:func:`~autospeed_rl.data.oversample`); a policy
trained on it needs an env stepping at that rate, which ``MetaWorldEnv`` (80 Hz) is not, so
evaluation refuses such data.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from types import MappingProxyType
from typing import ClassVar

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from autospeed_rl.data.scripted import (
    camera_meta,
    camera_settings,
    collect_successes,
    image_size_of,
)
from autospeed_rl.data.storage import delta_dims_of, reuse_collection, write_demonstrations
from autospeed_rl.envs.cameras import check_cameras, render_options
from autospeed_rl.envs.metaworld import (
    FREE_RADIUS,
    LIFT_HEIGHT,
    MetaWorldEnv,
    contact_distance,
    object_height,
)
from autospeed_rl.keys import PIXELS_KEY
from autospeed_rl.locks import folder_lock

__all__ = [
    "DemoSettings",
    "HumanPace",
    "PaceStep",
    "ScriptedExpert",
    "collect_metaworld",
    "record_episode",
]

PACE_MODELS = ("none", "random", "contact", "human")
#: Meta-World's action: an xyz hand displacement (delta dims) and the gripper (absolute).
METAWORLD_ACTION_KINDS = ["delta", "delta", "delta", "absolute"]
METAWORLD_DELTA_DIMS = delta_dims_of(METAWORLD_ACTION_KINDS)


@dataclass(frozen=True)
class DemoSettings:
    """Everything that determines a demonstration set (a rerun with equal settings reuses it).

    ``pace_model``, ``pace_min``, the radii, ``lift_height`` and the ``"human"`` model's
    ``cruise_range``, ``jitter_range``, ``pause_rate``, ``correction_rate``, ``correction``
    and ``gripper_rate`` (a recipe's ``data.human``) are described in the module docstring;
    ``seed`` seeds both the initial states and the operator of each episode. ``cameras``
    (none by default) are recorded at ``image_size`` and ``render_quality``
    (:class:`~autospeed_rl.envs.cameras.CameraRenderer`).
    """

    tasks: tuple[str, ...]
    num_demos: int
    pace_model: str = "none"
    pace_min: float = 1.0
    seed: int = 0
    max_steps: int = 500
    contact_radius: float = 0.02
    free_radius: float = FREE_RADIUS
    lift_height: float = LIFT_HEIGHT
    cruise_range: tuple[float, float] = (0.35, 0.55)
    jitter_range: tuple[float, float] = (0.5, 1.5)
    pause_rate: float = 0.03
    correction_rate: float = 0.05
    correction: float = 0.3
    gripper_rate: float = 0.1
    oversample: int = 1
    cameras: tuple[str, ...] = ()
    image_size: tuple[int, int] = (84, 84)
    render_quality: str = "full"

    #: What a collection that does not record a setting was made with (it was written
    #: before the setting existed): the operator's near-contact jitter was fixed then.
    UNRECORDED: ClassVar[Mapping[str, object]] = MappingProxyType({"jitter_range": [0.5, 1.5]})

    def __post_init__(self) -> None:
        check_cameras(self.cameras, self.image_size, self.render_quality)
        if self.pace_model not in PACE_MODELS:
            raise ValueError(f"pace_model must be one of {PACE_MODELS}, got {self.pace_model!r}.")
        if not 0 < self.pace_min <= 1:
            raise ValueError(f"pace_min must lie in (0, 1], got {self.pace_min}.")
        if self.num_demos < 1 or not self.tasks:
            raise ValueError("need at least one task and one demonstration per task.")
        if not 0 <= self.contact_radius < self.free_radius:
            raise ValueError("need 0 <= contact_radius < free_radius.")
        if not self.lift_height > 0:
            raise ValueError(f"lift_height must be > 0 metres, got {self.lift_height}.")
        if int(self.oversample) != self.oversample or self.oversample < 1:
            raise ValueError(f"oversample must be an integer >= 1, got {self.oversample}.")
        for name in ("cruise_range", "jitter_range"):
            if len(getattr(self, name)) != 2:
                raise ValueError(f"{name} must be [low, high], got {list(getattr(self, name))}.")
        low, high = self.cruise_range
        if self.pace_model == "human" and not self.pace_min <= low <= high <= 1:
            raise ValueError(
                f"cruise_range must satisfy pace_min={self.pace_min} <= low <= high <= 1, got "
                f"{tuple(self.cruise_range)}."
            )
        low, high = self.jitter_range
        if not 0 <= low <= high:
            raise ValueError(
                f"jitter_range must satisfy 0 <= low <= high, got {tuple(self.jitter_range)}."
            )
        if not (0 <= self.pause_rate < 1 and 0 <= self.correction_rate < 1):
            raise ValueError(
                "need 0 <= pause_rate < 1 and 0 <= correction_rate < 1, got "
                f"{self.pause_rate}, {self.correction_rate}."
            )
        if not 0 <= self.correction <= 1:
            raise ValueError(f"correction must lie in [0, 1], got {self.correction}.")
        if not 0 < self.gripper_rate <= 1:
            raise ValueError(f"gripper_rate must lie in (0, 1], got {self.gripper_rate}.")

    def to_dict(self) -> dict:
        """The settings as recorded in meta.json."""
        values = {
            **asdict(self),
            "tasks": list(self.tasks),
            "cruise_range": list(self.cruise_range),
            "jitter_range": list(self.jitter_range),
        }
        return camera_settings(values)

    @classmethod
    def from_config(cls, cfg) -> DemoSettings:
        """The settings of a recipe config (``env.tasks``, ``data.*``, ``seed``)."""
        human = cfg.data.human
        return cls(
            tasks=tuple(cfg.env.tasks),
            num_demos=cfg.data.num_demos,
            pace_model=cfg.data.pace_model,
            pace_min=cfg.data.pace_min,
            seed=cfg.seed,
            cruise_range=tuple(human.cruise_range),
            jitter_range=tuple(human.jitter_range),
            pause_rate=human.pause_rate,
            correction_rate=human.correction_rate,
            correction=human.correction,
            gripper_rate=human.gripper_rate,
            max_steps=cfg.data.max_steps,
            oversample=cfg.data.oversample,
            cameras=tuple(cfg.data.cameras),
            render_quality=cfg.data.render_quality,
            **image_size_of(cfg),
        )


@dataclass(frozen=True)
class PaceStep:
    """What the operator does at one step: the arm's pace, the stage, a pause, a drift.

    Attributes:
        pace: the fraction of the expert's arm displacement executed (0 during a pause).
        stage: 1 near contact, 0 in free motion
            (:func:`~autospeed_rl.envs.metaworld.contact_stage`).
        pause: whether the arm holds still (a hesitation).
        drift: ``[3]`` a displacement added to the arm command (a corrective motion's cause).
    """

    pace: float
    stage: int
    pause: bool
    drift: tuple[float, float, float] = (0.0, 0.0, 0.0)


class HumanPace:
    """The operator of one episode: a :class:`PaceStep` per step (see the module docstring).

    Where contact is comes from two functions of a state: ``heights`` (``[...]``, the heights
    of the objects an operator may carry) and ``distance(state, carried)`` (the hand's
    distance to the goal and the objects not ``carried``). They default to Meta-World's
    (:func:`~autospeed_rl.envs.metaworld.object_height`,
    :func:`~autospeed_rl.envs.metaworld.contact_distance`); LIBERO's collection passes its own.
    """

    def __init__(
        self,
        settings: DemoSettings,
        rng: np.random.Generator,
        *,
        heights: Callable = object_height,
        distance: Callable = contact_distance,
    ) -> None:
        self.settings, self.rng = settings, rng
        self.heights, self.distance = heights, distance
        self.periods = rng.uniform(40, 120, size=2)
        self.phases = rng.uniform(0, 2 * math.pi, size=2)
        self.cruise = float(rng.uniform(*settings.cruise_range))
        self._paused_until = -1
        self._rest_height = math.inf  # until step 1: nothing is carried
        self._gripper: float | None = None

    def smooth(self, step: int) -> float:
        """A smooth random signal in ``[0, 1]``."""
        waves = np.sin(2 * math.pi * step / self.periods + self.phases)
        return float(0.5 + 0.25 * waves.sum())

    def closeness(self, observation: np.ndarray, step: int) -> float:
        """0 beyond ``free_radius`` of the goal or an object not carried, 1 within
        ``contact_radius``; steps must come in order (step 1 gives the resting height)."""
        s = self.settings
        if step == 1:
            self._rest_height = np.asarray(self.heights(observation))
        carried = (self.heights(observation) - self._rest_height > s.lift_height) & (step >= 1)
        distance = float(self.distance(observation, carried))
        return float(np.clip((s.free_radius - distance) / (s.free_radius - s.contact_radius), 0, 1))

    def __call__(self, observation: np.ndarray, step: int) -> PaceStep:
        s = self.settings
        closeness = self.closeness(observation, step)
        stage = int(closeness > 0)
        if s.pace_model == "none":
            return PaceStep(1.0, stage, False)
        if s.pace_model == "random":
            return PaceStep(s.pace_min + (1 - s.pace_min) * self.smooth(step), stage, False)
        if s.pace_model == "contact":
            variation = 0.8 + 0.2 * self.smooth(step)
            pace = s.pace_min + (1 - s.pace_min) * (1 - closeness) * variation
            return PaceStep(pace, stage, False)
        # human: the draws happen every step in a fixed order, so that an episode is a pure
        # function of its seed
        pause_draw, length = self.rng.random(), int(self.rng.integers(2, 7))
        jitter, drift_draw = self.rng.uniform(*s.jitter_range), self.rng.random()
        direction = self.rng.normal(size=3)
        near = closeness > 0
        if near and step > self._paused_until and pause_draw < s.pause_rate:
            self._paused_until = step + length - 1
        if step <= self._paused_until:
            return PaceStep(0.0, stage, True)
        free_pace = self.cruise * (0.9 + 0.2 * self.smooth(step))
        pace = (1 - closeness) * free_pace + closeness * s.pace_min * jitter
        drift = (0.0, 0.0, 0.0)
        if near and drift_draw < s.correction_rate:
            drift = tuple(s.correction * direction / np.linalg.norm(direction))
        return PaceStep(float(pace), stage, False, drift)

    def gripper(self, command: float, operator: PaceStep) -> float:
        """The gripper command the operator issues for the expert's ``command`` this step.

        ``"human"``: a first-order lag at the step's pace (see the module docstring); the
        other models issue the expert's command.
        """
        if self.settings.pace_model != "human":
            return command
        if self._gripper is None:
            self._gripper = command
        rate = self.settings.gripper_rate * operator.pace
        self._gripper += rate * (command - self._gripper)
        return self._gripper


class ScriptedExpert:
    """Meta-World's scripted expert for ``task`` at full speed, as a policy.

    Reads ``"observation"`` ``[39]`` and writes ``"action"`` ``[4]``: the expert's action
    clipped to ``[-1, 1]`` (its gains overshoot the bound, which Meta-World clips anyway).
    The collectors slow it down; evaluated as it is, it is the fastest demonstrated motion,
    the reference that a sped-up policy's Len is measured against.

    Examples:
        >>> env = MetaWorldEnv("reach-v3")
        >>> _ = env.set_seed(0)
        >>> env.rollout(200, ScriptedExpert("reach-v3"))["next", "success"][-1].item()
        True
    """

    def __init__(self, task: str) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        if task not in ENV_POLICY_MAP:
            raise ValueError(f"no scripted expert for task {task!r} in metaworld.policies.")
        self.task, self.policy = task, ENV_POLICY_MAP[task]()

    def reset(self) -> None:
        """Nothing: the expert's action is a function of the state alone."""

    def action(self, observation: np.ndarray, pace: float = 1.0) -> np.ndarray:
        """``[4]`` float64: the clipped expert action at a state ``[39]`` (whatever the
        operator's ``pace``: the expert is closed loop and keeps no time)."""
        return np.clip(np.asarray(self.policy.get_action(observation), dtype=np.float64), -1, 1)

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get("observation").detach().cpu().numpy().astype(np.float64)
        return tensordict.set("action", torch.as_tensor(self.action(observation)).float())


def collect_metaworld(
    settings: DemoSettings, out_dir: str | Path, *, progress: bool = True
) -> Path:
    """Collects ``num_demos`` successful demonstrations per task into ``out_dir``.

    ``out_dir/buffer`` is a replay buffer on disk (``LazyMemmapStorage``), one row per step:
    ``observation`` [39], ``action`` [4] (what was executed), ``task`` [1], ``episode``,
    ``step``, ``stage``, ``pace``, ``pause``, ``("next", "done")`` [1] (True on each
    episode's last step), ``("next", "success")`` and, for each of ``settings.cameras``,
    its frame ``("pixels", camera)`` uint8 [3, h, w] at ``settings.image_size``.
    ``out_dir/meta.json`` holds the settings, ``attempts`` and
    ``successes`` per task, the action kinds (xyz delta, gripper absolute), the action
    bounds and the counts. Only successful episodes are kept; a task whose expert cannot
    reach ``num_demos`` successes in ``MAX_ATTEMPTS_PER_DEMO num_demos`` attempts
    (:mod:`~autospeed_rl.data.scripted`) is an error. Everything is written to a temporary
    folder first and moved into place at the end, so an interrupted run leaves nothing
    half-written; a rerun with the same settings returns the existing data, one with other
    settings replaces it (with a warning naming them), and a folder of another source or
    one that is not a demonstrations folder is refused
    (:func:`~autospeed_rl.data.storage.reuse_collection`).
    """
    out_dir = Path(out_dir)
    with folder_lock(out_dir, "a Meta-World collection"):  # from the check to the write
        if reuse_collection(
            out_dir, "metaworld", settings.to_dict(), unrecorded=settings.UNRECORDED
        ):
            return out_dir
        experts = [ScriptedExpert(task) for task in settings.tasks]  # unknown tasks fail first

        @contextlib.contextmanager
        def make_recorder(task_id: int, task: str):
            env = MetaWorldEnv(
                task,
                task_id=task_id,
                max_steps=settings.max_steps,
                **render_options(settings.cameras, settings.image_size, settings.render_quality),
            )
            try:
                yield lambda seed: record_episode(env, experts[task_id], settings, seed)
            finally:
                env.close()  # its cameras' OpenGL context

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
            "fps": MetaWorldEnv.fps * settings.oversample,
            "oversample": settings.oversample,
            **camera_meta(settings),
        }
        return write_demonstrations(data, meta, out_dir)


def record_episode(
    env,
    expert,
    settings: DemoSettings,
    seed: int,
    *,
    heights: Callable = object_height,
    distance: Callable = contact_distance,
) -> TensorDict | None:
    """One episode of ``expert`` in ``env`` from the seeded initial state, at the pace of
    ``settings`` (its operator drawn from ``seed`` too, a :class:`HumanPace` with
    ``heights`` and ``distance``): the recorded steps, or None if it does not succeed within
    ``settings.max_steps``.

    ``expert`` is reset after the env and gives ``action(state, pace)`` at each step: the
    last action dim is the gripper, the others the arm's, which the operator slows by
    ``pace`` (the first three, the hand's position, also take its corrective drift); an
    expert that times its own skills counts ``pace`` as its clock.
    """
    pace = HumanPace(settings, np.random.default_rng(seed), heights=heights, distance=distance)
    env.set_seed(seed)
    td = env.reset()
    expert.reset()
    columns = {"observation": [], "action": [], "stage": [], "pace": [], "pause": []}
    frames = []
    for step in range(settings.max_steps):
        observation = td["observation"].numpy().astype(np.float64)
        if settings.cameras:
            frames.append(td[PIXELS_KEY])
        # clipped first (what the arm would do), then slowed down: slowing the unclipped
        # command would often lose the pace to the clip
        operator = pace(observation, step)
        action = expert.action(observation, operator.pace)
        action[:-1] *= operator.pace
        action[:3] += operator.drift
        action[:-1] = np.clip(action[:-1], -1, 1)
        action[-1] = pace.gripper(action[-1], operator)
        td["action"] = torch.as_tensor(action, dtype=torch.float32)
        td = env.step(td)
        values = (observation, action, operator.stage, operator.pace, operator.pause)
        for key, value in zip(columns, values, strict=True):
            columns[key].append(value)
        if td["next", "success"].item():
            length = step + 1
            done = torch.zeros(length, 1, dtype=torch.bool)
            done[-1] = True
            images = {PIXELS_KEY: torch.stack(frames)} if frames else {}
            return TensorDict(
                {
                    **images,
                    "observation": torch.as_tensor(np.stack(columns["observation"])).float(),
                    "action": torch.as_tensor(np.stack(columns["action"])).float(),
                    "task": torch.full((length, 1), env.task_id),
                    "step": torch.arange(length),
                    "stage": torch.as_tensor(columns["stage"]),
                    "pace": torch.as_tensor(columns["pace"]).float(),
                    "pause": torch.as_tensor(columns["pause"]),
                    ("next", "done"): done,
                    ("next", "success"): done.clone(),
                },
                batch_size=[length],
            )
        if td["next", "done"].item():
            return None
        td = td["next"]
    return None
