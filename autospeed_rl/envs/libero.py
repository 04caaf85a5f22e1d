"""LiberoEnv: one LIBERO task as a TorchRL env (state observations, optional cameras)."""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from autospeed_rl.envs._results import done_spec, step_result
from autospeed_rl.envs.cameras import CameraObservations
from autospeed_rl.envs.metaworld import above_resting_height

__all__ = [
    "FREE_RADIUS",
    "INITIAL_STATES",
    "LIBERO_10",
    "LIFT_HEIGHT",
    "MAX_JOINTS",
    "MAX_OBJECTS",
    "OBS_DIM",
    "PROPRIO_DIM",
    "LiberoEnv",
    "libero_contact_distance",
    "libero_object_heights",
    "libero_stage",
]

#: The ten tasks of LIBERO-10 (``libero_10``, also called LIBERO-Long), in the benchmark's order.
LIBERO_10 = (
    "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
    "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket",
    "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
    "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
    "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate",
    "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
    "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate",
    "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
    "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove",
    "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it",
)

#: robosuite's ``robot0_proprio-state``: joint positions, their cosines and sines, joint
#: velocities (7 each), the end effector's position (3) and quaternion (4, robosuite's xyzw),
#: the two finger positions and velocities (2 each).
PROPRIO_DIM = 39
_EEF = slice(28, 31)
#: The objects of interest (the task's BDDL ``:obj_of_interest``) the observation has room
#: for, and the articulations (drawers, doors, knobs) of those objects: LIBERO-10's most.
MAX_OBJECTS, MAX_JOINTS = 4, 3
_POSE = 7  # a position (3) and a quaternion (4)
OBS_DIM = PROPRIO_DIM + MAX_OBJECTS * _POSE + MAX_JOINTS
#: Tries at placing a scene's fixtures before a reset gives up.
_PLACEMENT_ATTEMPTS = 100
#: How far above its height at step 1 an object counts as carried (metres).
LIFT_HEIGHT = 0.01
#: Near contact: the hand within this distance of an object of interest it does not carry.
FREE_RADIUS = 0.10
#: Where a reset starts: the task's official initial states, or a placement drawn anew.
INITIAL_STATES = ("official", "sampled")


@functools.cache
def _suite(suite: str):
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    if suite not in suites:
        raise ValueError(f"suite: {suite!r} is not a LIBERO suite; they are {sorted(suites)}.")
    return suites[suite]()


def _task_files(suite: str, task: str) -> tuple[str, np.ndarray]:
    """The BDDL file of ``task`` in ``suite`` and its official initial states ``[N, S]``."""
    from libero.libero import get_libero_path

    tasks = _suite(suite)
    names = tasks.get_task_names()
    if task not in names:
        raise ValueError(f"task: {task!r} is not a task of {suite}; its tasks are {names}.")
    index = names.index(task)
    info = tasks.get_task(index)
    bddl = os.path.join(get_libero_path("bddl_files"), info.problem_folder, info.bddl_file)
    return bddl, np.asarray(tasks.get_task_init_states(index))


class LiberoEnv(CameraObservations, EnvBase):
    """A LIBERO task (robosuite's Franka Panda under operational-space control) as a TorchRL env.

    - ``"action"`` ``[7]`` in ``[-1, 1]``: the end effector's position and axis-angle
      rotation displacements (delta dims, ``0:6``; robosuite's ``OSC_POSE`` scales them to
      5 cm and 0.5 rad a step) and the gripper command (``6``, absolute: -1 open, 1 closed).
    - ``"observation"`` ``[70]`` float32, the same layout for every task, so that one policy
      can read all of a suite's tasks:

      ===========  ===================================================================
      ``0:39``     robosuite's ``robot0_proprio-state`` (:data:`PROPRIO_DIM`): joint
                   positions, cosines, sines, velocities; end effector xyz ``28:31``
                   and quaternion; finger positions and velocities
      ``39:67``    the task's objects of interest (BDDL ``:obj_of_interest``), in its
                   order: per object xyz and wxyz quaternion of its body; zeros past the
                   task's count (at most :data:`MAX_OBJECTS`)
      ``67:70``    the positions of those objects' hinges and slides (a drawer, the
                   microwave's door, the stove's knob), zeros past their count (at most
                   :data:`MAX_JOINTS`)
      ===========  ===================================================================

      LIBERO's own ``object-state`` is left out: its size differs between tasks, and it
      holds the distractors but not the fixtures (the cabinet, the stove) that the task acts on.
    - ``("next", "success")`` ``[1]``: LIBERO's success predicate (``check_success``). It is
      an observation, not a done key; the episode terminates on success when
      ``end_on_success`` and is truncated after ``max_steps``. ``("next", "reward")`` is 1
      on success, else 0.
    - ``"task"`` ``[1]`` (long): ``task_id``, for multi-task policies (one env per task).
    - ``("pixels", camera)`` ``[3, h, w]`` uint8 for each of ``camera``, only when
      ``pixels=True``, rendered the right way up by a
      :class:`~autospeed_rl.envs.cameras.CameraRenderer` (robosuite's own renderer, whose
      images LIBERO stores upside down, is not made). LIBERO's policies see ``agentview``
      and ``robot0_eye_in_hand`` at 128 x 128.
    - Seeded resets from the task's official initial states (50 per task): :meth:`set_seed`
      with ``s`` makes the next reset start from state ``s mod 50``, and each later reset
      from the next one (``s + 1``, ...), so evaluation seeds ``s, s + 1, ...`` visit the
      official states in order (unseeded: from state 0). The states hold the robot and the
      objects but not the fixtures, which LIBERO places anew at each reset within a
      centimetre or so: from the reset's seed here, so that a seed is one scene. A reset
      restores the state without rebuilding the scene (robosuite's ``hard_reset=False``),
      then lets the physics settle for ``settle_steps`` steps of no motion, as LIBERO's
      evaluation scripts do (5); those steps are not counted in ``max_steps``.
      ``initial_states="sampled"`` starts instead from a placement of the objects that
      LIBERO's reset draws from the task's BDDL regions (seeded by the reset's seed, so that
      seed ``s`` is one scene): the states the official ones were drawn from, for
      demonstrations that must not share the evaluation's initial states.

    Args:
        task: a task name of ``suite``, e.g. ``LIBERO_10[0]`` (see :data:`LIBERO_10`).

    Keyword Args:
        suite: the LIBERO suite the task is in. Defaults to ``"libero_10"``.
        task_id: the integer written as ``"task"``. Defaults to 0.
        end_on_success: terminate at success. Defaults to True.
        max_steps: truncation. Defaults to 520 (the limit of OpenVLA's LIBERO-10
            evaluation).
        settle_steps: steps of no motion (the gripper open) after a reset. Defaults to 5.
        initial_states: ``"official"`` (the task's 50) or ``"sampled"`` (drawn at each
            reset from the BDDL's placement regions). Defaults to ``"official"``.
        pixels: also return camera images. Defaults to False.
        camera: the camera, or cameras, whose images are returned. Defaults to
            ``("agentview", "robot0_eye_in_hand")``.
        size: the images' ``(height, width)``. Defaults to ``(128, 128)``.
        render_quality: ``"full"`` or ``"fast"`` (see
            :class:`~autospeed_rl.envs.cameras.CameraRenderer`). Defaults to ``"full"``.

    The class knows its rate and how its states are read: ``fps`` (LIBERO's 20 Hz control),
    :meth:`stage` and :meth:`hand`. Building an env loads its scene (a few seconds); it needs
    the ``libero`` extra (``pip install autospeed-rl[libero]``).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = LiberoEnv(LIBERO_10[0])  # doctest: +SKIP
        >>> check_env_specs(env)  # doctest: +SKIP
        >>> env.rollout(3)["next", "observation"].shape  # doctest: +SKIP
        torch.Size([3, 70])
    """

    #: Control steps per second.
    fps = 20

    @staticmethod
    def stage(task: str, observations: torch.Tensor) -> torch.Tensor:
        """``[T]``: the stage of each step of one episode (:func:`libero_stage`; the same
        rule for every task)."""
        return libero_stage(observations)

    @staticmethod
    def hand(observation: torch.Tensor) -> torch.Tensor:
        """``[..., 3]``: the end effector's position."""
        return observation[..., _EEF]

    def __init__(
        self,
        task: str,
        *,
        suite: str = "libero_10",
        task_id: int = 0,
        end_on_success: bool = True,
        max_steps: int = 520,
        settle_steps: int = 5,
        initial_states: str = "official",
        pixels: bool = False,
        camera: str | Sequence[str] = ("agentview", "robot0_eye_in_hand"),
        size: tuple[int, int] = (128, 128),
        render_quality: str = "full",
    ) -> None:
        from libero.libero.envs.env_wrapper import ControlEnv

        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}.")
        if settle_steps < 0:
            raise ValueError(f"settle_steps must be at least 0, got {settle_steps}.")
        if initial_states not in INITIAL_STATES:
            raise ValueError(
                f"initial_states must be one of {INITIAL_STATES}, got {initial_states!r}."
            )
        bddl, self._init_states = _task_files(suite, task)
        super().__init__(batch_size=torch.Size([]))
        self.task, self.suite, self.task_id = task, suite, int(task_id)
        self.end_on_success, self.max_steps = bool(end_on_success), int(max_steps)
        self.settle_steps, self.initial_states = int(settle_steps), initial_states
        # robosuite's horizon and done are left to this class: truncation is max_steps
        self._env = ControlEnv(
            bddl_file_name=bddl,
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            hard_reset=False,
            ignore_done=True,
            horizon=self.max_steps + 1,
        )
        self._poses, self._joints = self._layout()
        self._next_state, self._steps = 0, 0
        self.action_spec = Bounded(-1.0, 1.0, shape=(7,))
        # success is an observation, not a done flag: rollouts stop on every done key
        self.observation_spec = Composite(
            observation=Unbounded(shape=(OBS_DIM,)),
            task=Unbounded(shape=(1,), dtype=torch.int64),
            success=Categorical(2, shape=(1,), dtype=torch.bool),
        )
        self.reward_spec = Unbounded(shape=(1,))
        self.full_done_spec = done_spec()
        if pixels:
            sim = self._env.sim
            self._add_cameras(sim.model._model, sim.data._data, camera, size, render_quality)

    @property
    def unwrapped(self):
        """The robosuite environment (its ``sim`` holds the MuJoCo model and data)."""
        return self._env.env

    @property
    def steps(self) -> int:
        """Control steps taken since the last reset (its settle steps not counted)."""
        return self._steps

    @property
    def init_states(self) -> np.ndarray:
        """``[N, S]``: the task's official initial states (MuJoCo states, flattened)."""
        return self._init_states

    @property
    def objects_of_interest(self) -> list[str]:
        """The task's objects of interest, in the observation's order."""
        return list(self.unwrapped.obj_of_interest)

    def _layout(self) -> tuple[list[int], list[int]]:
        """The body ids of the objects of interest and the qpos addresses of their hinges
        and slides, in the observation's order."""
        import mujoco

        model = self._env.sim.model._model
        names = self.objects_of_interest
        if len(names) > MAX_OBJECTS:
            raise ValueError(
                f"{self.task!r} has {len(names)} objects of interest {names}; the observation "
                f"has room for {MAX_OBJECTS}."
            )
        bodies = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{n}_main") for n in names]
        missing = [name for name, body in zip(names, bodies, strict=True) if body < 0]
        if missing:
            raise ValueError(f"{self.task!r}: no body '<name>_main' for the objects {missing}.")
        moving = (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)
        joint_names = [
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or "" for j in range(model.njnt)
        ]
        joints = [
            int(model.jnt_qposadr[j])
            for name in names
            for j in range(model.njnt)
            if model.jnt_type[j] in moving and joint_names[j].startswith(f"{name}_")
        ]
        if len(joints) > MAX_JOINTS:
            raise ValueError(
                f"{self.task!r}: its objects of interest have {len(joints)} hinges and slides; "
                f"the observation has room for {MAX_JOINTS}."
            )
        return bodies, joints

    def _observation(self, proprio: np.ndarray) -> torch.Tensor:
        data = self._env.sim.data._data
        observation = np.zeros(OBS_DIM)
        observation[:PROPRIO_DIM] = proprio
        for k, body in enumerate(self._poses):
            start = PROPRIO_DIM + k * _POSE
            observation[start : start + 3] = data.xpos[body]
            observation[start + 3 : start + _POSE] = data.xquat[body]
        start = PROPRIO_DIM + MAX_OBJECTS * _POSE
        observation[start : start + len(self._joints)] = data.qpos[self._joints]
        return torch.as_tensor(observation, dtype=torch.float32)

    def _set_seed(self, seed: int | None) -> None:
        self._next_state = 0 if seed is None else int(seed)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        # a reset places the fixtures (the cabinet, the microwave: not in the initial
        # states) anew, from numpy's global generator: seeded here by the reset's own seed,
        # and the caller's generator left as it was
        from robosuite.utils.errors import RandomizationError

        caller = np.random.get_state()
        np.random.seed(self._next_state % 2**32)
        try:
            for attempt in range(_PLACEMENT_ATTEMPTS):  # LIBERO's own reset retries forever
                try:
                    self.unwrapped.reset()
                    break
                except RandomizationError:
                    if attempt == _PLACEMENT_ATTEMPTS - 1:
                        raise
        finally:
            np.random.set_state(caller)
        # the soft reset keeps the gripper's command (it moves at a fixed rate towards each
        # action's sign) from the last episode, where a hard reset builds the gripper anew:
        # zero it, so that an episode does not depend on the one before
        for robot in self.unwrapped.robots:
            robot.gripper.current_action = np.zeros(robot.gripper.dof)
        if self.initial_states == "official":
            state = self._init_states[self._next_state % len(self._init_states)]
        else:  # the placement that the reset just drew
            state = self._env.sim.get_state().flatten()
        self._next_state += 1
        observation = self._env.set_init_state(state)
        settle = np.zeros(7)
        settle[6] = -1.0  # open
        for _ in range(self.settle_steps):
            observation, _, _, _ = self._env.step(settle)
        self._steps = 0
        proprio = observation["robot0_proprio-state"]
        return step_result(self._observation(proprio), self.task_id, self._images())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        observation, _, _, _ = self._env.step(action)
        self._steps += 1
        success = bool(self._env.check_success())
        return step_result(
            self._observation(observation["robot0_proprio-state"]),
            self.task_id,
            self._images(),
            reward=float(success),
            success=success,
            terminated=success and self.end_on_success,
            truncated=self._steps >= self.max_steps,
        )

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Also frees the simulation."""
        if getattr(self, "_env", None) is not None:
            self._env.close()
            self._env = None
        super().close(raise_if_closed=raise_if_closed)


def libero_contact_distance(observations: np.ndarray | torch.Tensor, carried):
    """``[...]``: the end effector's distance to the nearest object of interest in LIBERO
    states ``[..., 70]`` that is present and not ``carried`` (bool ``[..., MAX_OBJECTS]``),
    to each object's body origin; infinite where there is none."""
    lib = torch if torch.is_tensor(observations) else np
    position, present = _object_positions(observations)
    distance = lib.linalg.norm(observations[..., None, _EEF] - position, axis=-1)
    return lib.amin(lib.where(present & ~carried, distance, lib.inf), -1)


def libero_object_heights(observations: np.ndarray | torch.Tensor):
    """``[..., MAX_OBJECTS]``: the heights of the objects of interest in LIBERO states
    ``[..., 70]`` (zeros in the empty slots)."""
    return _object_positions(observations)[0][..., 2]


def _object_positions(observations):
    """``[..., MAX_OBJECTS, 3]`` the objects' positions and ``[..., MAX_OBJECTS]`` whether the
    slot holds one (its quaternion is not zero)."""
    start = PROPRIO_DIM
    objects = observations[..., start : start + MAX_OBJECTS * _POSE]
    objects = objects.reshape(*objects.shape[:-1], MAX_OBJECTS, _POSE)
    return objects[..., :3], (objects[..., 3:] != 0).any(-1)


def libero_stage(
    observations: np.ndarray | torch.Tensor,
    free_radius: float = FREE_RADIUS,
    lift_height: float = LIFT_HEIGHT,
):
    """``[T]`` stage of one episode's LIBERO states ``[T, 70]``: 1 near contact, 0 in free motion.

    Near contact: the end effector within ``free_radius`` of an object of interest that it
    does not carry (Meta-World's rule, with the objects of interest as its object and goal).
    An object is carried where its height is more than ``lift_height`` above its height at
    step 1 (the first state after a physics step); the observation's empty object slots
    (zero quaternions) never count. Two approximations: the distance is to each object's
    body origin, which for a large fixture (the cabinet, the microwave) lies some
    centimetres from the part the hand acts on; and an object left on a raised fixture (a
    moka pot on the stove) stays "carried".
    """
    if observations.ndim != 2 or observations.shape[0] < 1 or observations.shape[1] != OBS_DIM:
        raise ValueError(
            f"observations must be one episode's states [T, {OBS_DIM}] with T >= 1, got "
            f"{tuple(observations.shape)}."
        )
    carried = above_resting_height(libero_object_heights(observations), lift_height)
    return (libero_contact_distance(observations, carried) < free_radius) * 1
