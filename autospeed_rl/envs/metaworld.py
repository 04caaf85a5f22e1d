"""MetaWorldEnv: one Meta-World v3 task as a TorchRL env (state observations)."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from autospeed_rl.envs._results import done_spec, step_result
from autospeed_rl.envs.cameras import CameraObservations

__all__ = [
    "FREE_RADIUS",
    "LIFT_HEIGHT",
    "MT10",
    "MetaWorldEnv",
    "above_resting_height",
    "contact_distance",
    "contact_stage",
    "hand_position",
    "lifted",
    "object_height",
]

#: The ten tasks of Meta-World's MT10 benchmark.
MT10 = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)

# Where the state observation keeps the hand, the (first) object, its height and the goal.
_HAND, _OBJECT, _OBJECT_Z, _GOAL = slice(0, 3), slice(4, 7), 6, slice(36, 39)
#: How far above its resting height an object counts as carried (metres).
LIFT_HEIGHT = 0.01
#: Near contact: the hand within this distance of the goal or of an object it does not carry.
FREE_RADIUS = 0.10


@functools.cache
def _mt1_goals(task: str, seed: int) -> tuple[type, tuple]:
    """Meta-World's MT1 benchmark of ``task`` at ``seed``: the task's env class and its 50
    goals (immutable ``Task`` records), the same for every env made in this process."""
    import metaworld

    if task not in metaworld.ALL_V3_ENVIRONMENTS:
        raise ValueError(
            f"task: {task!r} is not a Meta-World v3 task; they are "
            f"{sorted(metaworld.ALL_V3_ENVIRONMENTS)}."
        )
    benchmark = metaworld.MT1(task, seed=seed)
    return benchmark.train_classes[task], tuple(benchmark.train_tasks)


class MetaWorldEnv(CameraObservations, EnvBase):
    """A Meta-World v3 task (``gymnasium.make("Meta-World/MT1", ...)``) as a TorchRL env.

    - ``"observation"`` ``[39]`` float32: hand position, gripper opening, object poses, the
      previous frame's copy of those, and the goal. Meta-World declares some of these
      bounds with zero width (and its observations leave them): the spec is unbounded.
    - ``"action"`` ``[4]`` in ``[-1, 1]``: an xyz displacement of the hand (delta dims) and
      the gripper command (absolute).
    - ``("next", "success")`` from ``info["success"]``; the episode terminates on success
      when ``end_on_success`` (so that steps to success can be counted) and is truncated at
      ``max_steps``.
    - ``"task"`` ``[1]`` (long): ``task_id``, for multi-task policies (one env per task).
    - ``("pixels", camera)`` ``[3, h, w]`` uint8 for each of ``camera``, only when
      ``pixels=True``: rendered straight at ``size`` (84 x 84 by default, as BAKU's
      Meta-World policies see it) by a :class:`~autospeed_rl.envs.cameras.CameraRenderer`
      (headless: ``MUJOCO_GL=egl``). Meta-World's cameras: ``corner``, ``corner2``,
      ``corner3``, ``topview``, ``behindGripper``, ``gripperPOV``.
    - Seeded resets: :meth:`set_seed` reseeds both the choice among the benchmark's goal
      variations and the simulator. Those variations are drawn once from
      ``benchmark_seed`` when the env is built, so keep it fixed to compare methods.

    Args:
        task: a Meta-World v3 task name, e.g. ``"pick-place-v3"`` (see :data:`MT10`).

    Keyword Args:
        task_id: the integer written as ``"task"``. Defaults to 0.
        end_on_success: terminate at success. Defaults to True.
        max_steps: truncation. Defaults to 500 (Meta-World's episode length).
        benchmark_seed: seeds the benchmark's goal variations. Defaults to 0.
        pixels: also return camera images. Defaults to False.
        camera: the camera, or cameras, whose images are returned. Defaults to
            ``"corner2"``.
        size: the images' ``(height, width)``. Defaults to ``(84, 84)``.
        render_quality: ``"full"`` or ``"fast"`` (without shadows, reflections and
            multisampling, the most costly parts of a frame on a software OpenGL; see
            :class:`~autospeed_rl.envs.cameras.CameraRenderer`). Defaults to ``"full"``.

    The class knows its rate and how its states are read: ``fps`` (Meta-World's 80 Hz
    control), :meth:`stage` and :meth:`hand`.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = MetaWorldEnv("reach-v3")
        >>> check_env_specs(env)
        >>> env.rollout(3)["next", "observation"].shape
        torch.Size([3, 39])
        >>> env = MetaWorldEnv("reach-v3", pixels=True, camera=["corner2", "topview"])
        >>> env.reset()["pixels", "topview"].shape
        torch.Size([3, 84, 84])
    """

    #: Control steps per second.
    fps = 80

    @staticmethod
    def stage(task: str, observations: torch.Tensor) -> torch.Tensor:
        """``[T]``: the stage of each step of one episode (:func:`contact_stage`; the same
        rule for every task)."""
        return contact_stage(observations)

    @staticmethod
    def hand(observation: torch.Tensor) -> torch.Tensor:
        """``[..., 3]``: the hand position (:func:`hand_position`)."""
        return hand_position(observation)

    def __init__(
        self,
        task: str,
        *,
        task_id: int = 0,
        end_on_success: bool = True,
        max_steps: int = 500,
        benchmark_seed: int = 0,
        pixels: bool = False,
        camera: str | Sequence[str] = "corner2",
        size: tuple[int, int] = (84, 84),
        render_quality: str = "full",
    ) -> None:
        import gymnasium
        import metaworld

        super().__init__(batch_size=torch.Size([]))
        self.task, self.task_id = task, int(task_id)
        self.end_on_success, self.max_steps = bool(end_on_success), int(max_steps)
        # gymnasium.make("Meta-World/MT1", env_name=task, seed=benchmark_seed,
        # max_episode_steps=max_steps, terminate_on_success=False, disable_env_checker=True),
        # wrapper for wrapper (test_metaworld checks it against make's), from the benchmark's
        # goals sampled once per process: sampling them resets a fresh simulation 50 times,
        # most of what making one env costs
        env_class, goals = _mt1_goals(task, int(benchmark_seed))
        inner = metaworld._init_each_env(env_cls=env_class, tasks=list(goals), seed=benchmark_seed)
        self._env = gymnasium.wrappers.TimeLimit(
            gymnasium.wrappers.OrderEnforcing(inner), max_episode_steps=self.max_steps
        )
        self._seed = benchmark_seed
        self.action_spec = Bounded(-1.0, 1.0, shape=(4,))
        # success is an observation, not a done flag: rollouts stop on every done key
        self.observation_spec = Composite(
            observation=Unbounded(shape=(39,)),
            task=Unbounded(shape=(1,), dtype=torch.int64),
            success=Categorical(2, shape=(1,), dtype=torch.bool),
        )
        self.reward_spec = Unbounded(shape=(1,))
        self.full_done_spec = done_spec()
        if pixels:
            self._add_cameras(
                self.unwrapped.model, self.unwrapped.data, camera, size, render_quality
            )

    @property
    def unwrapped(self):
        """The Meta-World simulation (hand, object and goal positions live here)."""
        return self._env.unwrapped

    def _set_seed(self, seed: int | None) -> None:
        from gymnasium.utils import seeding
        from metaworld.wrappers import RandomTaskSelectWrapper

        seed = self._seed if seed is None else int(seed)
        wrapper = self._env
        while hasattr(wrapper, "env"):
            if isinstance(wrapper, RandomTaskSelectWrapper):
                wrapper.np_random, _ = seeding.np_random(seed)
            wrapper = wrapper.env
        self.unwrapped.seed(seed)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        observation, _ = self._env.reset()
        observation = torch.as_tensor(observation, dtype=torch.float32)
        return step_result(observation, self.task_id, self._images())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        observation, reward, _, truncated, info = self._env.step(action)
        success = bool(info["success"])
        return step_result(
            torch.as_tensor(observation, dtype=torch.float32),
            self.task_id,
            self._images(),
            reward=reward,
            success=success,
            terminated=success and self.end_on_success,
            truncated=bool(truncated),
        )


def hand_position(observation: np.ndarray | torch.Tensor):
    """``[..., 3]``: the hand position of Meta-World states ``[..., 39]`` (metres)."""
    return observation[..., _HAND]


def object_height(observation: np.ndarray | torch.Tensor):
    """``[...]``: the height of the (first) object of Meta-World states ``[..., 39]``."""
    return observation[..., _OBJECT_Z]


def lifted(observations: np.ndarray | torch.Tensor, lift_height: float = LIFT_HEIGHT):
    """``[T]`` bool: whether the object of one episode's states ``[T, 39]`` is carried.

    True where the object is more than ``lift_height`` above its height at step 1 (the first
    state after a physics step); never at step 0.
    """
    return above_resting_height(object_height(observations), lift_height)


def above_resting_height(height: np.ndarray | torch.Tensor, lift_height: float = LIFT_HEIGHT):
    """``[T, ...]`` bool: where the heights ``[T, ...]`` of one episode's objects are more than
    ``lift_height`` above their height at step 1 (the first state after a physics step,
    the resting one); never at step 0."""
    carried = height - height[min(1, len(height) - 1)] > lift_height
    carried[0] = False
    return carried


def contact_distance(observation: np.ndarray | torch.Tensor, carried):
    """``[...]``: the hand's distance to the goal, or to the nearer of the object and the goal
    where the object is not ``carried`` (bool ``[...]``, see :func:`lifted`)."""
    lib = torch if torch.is_tensor(observation) else np
    hand = observation[..., _HAND]
    to_object = lib.linalg.norm(hand - observation[..., _OBJECT], axis=-1)
    to_goal = lib.linalg.norm(hand - observation[..., _GOAL], axis=-1)
    return lib.where(carried, to_goal, lib.minimum(to_object, to_goal))


def contact_stage(
    observations: np.ndarray | torch.Tensor,
    free_radius: float = FREE_RADIUS,
    lift_height: float = LIFT_HEIGHT,
):
    """``[T]`` stage of one episode's Meta-World states ``[T, 39]``: 1 near contact, 0 in free
    motion (the hand within ``free_radius`` of the goal, or of an object it does not carry)."""
    carried = lifted(observations, lift_height)
    return (contact_distance(observations, carried) < free_radius) * 1
