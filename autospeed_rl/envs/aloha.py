"""AlohaEnv: the bimanual ALOHA simulation (ACT's transfer-cube and insertion) as a TorchRL env.

The physics, the action mapping and the rewards are gym_aloha's (``gym_aloha.tasks.sim``), stepped
directly on a :class:`dm_control.mujoco.Physics` so that nothing is rendered unless pixels
are asked for (gym_aloha's own env renders three cameras every step, about 5 steps/s).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from autospeed_rl.envs._results import done_spec
from autospeed_rl.envs.cameras import CameraObservations

__all__ = [
    "ALOHA_TASKS",
    "HIGH_GAIN_FACTOR",
    "OBS_DIM",
    "REWARD_LEVELS",
    "AlohaEnv",
    "aloha_stage",
    "pinch_positions",
    "sample_object_poses",
]

#: The two bimanual tasks of ACT's simulation benchmark.
ALOHA_TASKS = ("transfer_cube", "insertion")
#: What each value of a task's staged reward (gym_aloha's ``get_reward``) means, 0 to 4.
#: Transfer cube: 3 is the left gripper touching the cube, 4 the left holding it off the
#: table; insertion: 3 is the peg touching the socket in the air, 4 the peg touching the pin.
REWARD_LEVELS = {
    "transfer_cube": ("none", "right touches", "lifted", "left touches", "transferred"),
    "insertion": ("none", "both touch", "both lifted", "peg touches socket", "inserted"),
}
#: Length of ``"observation"`` (the same for both tasks, see :class:`AlohaEnv`).
OBS_DIM = 48
#: How much ``high_gain=True`` multiplies the arm joints' position gains by.
HIGH_GAIN_FACTOR = 3.0

# Observation layout (see AlohaEnv).
QPOS, QVEL = slice(0, 14), slice(14, 28)
LEFT_PINCH, RIGHT_PINCH = slice(28, 31), slice(31, 34)
OBJECT_A, OBJECT_B = slice(34, 41), slice(41, 48)
# The arm joints among the action's 14 dims (the other two are the grippers).
ARM_JOINTS = [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]
# The arm joints among the 16 position actuators (the other four drive the fingers).
_ARM_ACTUATORS = [0, 1, 2, 3, 4, 5, 8, 9, 10, 11, 12, 13]
_FINGERS = {
    side: (f"vx300s_{side}/10_left_gripper_finger", f"vx300s_{side}/10_right_gripper_finger")
    for side in ("left", "right")
}
# aloha_stage: a gripper closer than this to an object is near contact; an object lower than
# this rests on the table (the cube's and the peg's centres rest at about 0.02 m).
STAGE_RADIUS, LIFTED_Z = 0.06, 0.05
# aloha_stage, insertion: peg and socket centres closer than this are being mated.
MATING_DISTANCE = 0.2


def _task_parts(task: str):
    """gym_aloha's joint-position model file and task class for ``task``."""
    from gym_aloha.constants import ASSETS_DIR
    from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask

    if task not in ALOHA_TASKS:
        raise ValueError(f"unknown ALOHA task {task!r}; choose one of {ALOHA_TASKS}.")
    model = ASSETS_DIR / f"bimanual_viperx_{task}.xml"
    return model, (TransferCubeTask if task == "transfer_cube" else InsertionTask)


def sample_object_poses(task: str, rng: np.random.Generator) -> np.ndarray:
    """``[7]`` (cube) or ``[14]`` (peg, socket): an initial placement, xyz + wxyz quaternion.

    gym_aloha's ``sample_box_pose`` / ``sample_insertion_pose`` (ACT's ranges), seeded with an
    integer drawn from ``rng``: a Generator seeded with ``s`` gives the same placement.
    """
    from gym_aloha.utils import sample_box_pose, sample_insertion_pose

    seed = int(rng.integers(2**31))
    if task == "transfer_cube":
        return sample_box_pose(seed)
    if task == "insertion":
        return np.concatenate(sample_insertion_pose(seed))
    raise ValueError(f"unknown ALOHA task {task!r}; choose one of {ALOHA_TASKS}.")


def pinch_points(physics) -> np.ndarray:
    """``[6]``: the left and the right gripper's pinch point (midpoint of its two fingers)."""
    xpos = physics.named.data.geom_xpos
    return np.concatenate([(xpos[a] + xpos[b]) / 2 for a, b in _FINGERS.values()])


def observation_of(task_model, physics) -> np.ndarray:
    """``[OBS_DIM]`` float64: the state observation (layout in :class:`AlohaEnv`)."""
    objects = np.zeros(14)
    free = physics.data.qpos[16:]  # the objects' free joints follow the 16 arm joints
    objects[: free.shape[0]] = free
    return np.concatenate(
        [task_model.get_qpos(physics), task_model.get_qvel(physics), pinch_points(physics), objects]
    )


class AlohaEnv(CameraObservations, EnvBase):
    """ACT's bimanual ALOHA simulation tasks (gym_aloha's physics and rewards) as a TorchRL env.

    Two ViperX 300s arms under joint position control at 50 Hz (``DT = 0.02`` s, ten MuJoCo
    steps of 2 ms), from ACT's start pose.

    - ``"action"`` ``[14]``: absolute joint targets, ``[left arm (6), left gripper (1), right
      arm (6), right gripper (1)]``; arm targets in radians bounded by the joint ranges, the
      grippers normalised to ``[0, 1]`` (0 closed, 1 open; gym_aloha's
      ``unnormalize_puppet_gripper_position`` maps them to the finger servos).
    - ``"observation"`` ``[48]`` float32, the same layout for both tasks:

      ===========  ===================================================================
      ``0:14``     qpos, as the action (grippers normalised: ``normalize_puppet_gripper_position``)
      ``14:28``    qvel (gripper velocities normalised the same way)
      ``28:31``    left gripper pinch point xyz (midpoint of its fingers), world frame, m
      ``31:34``    right gripper pinch point xyz
      ``34:41``    transfer cube: the cube; insertion: the peg (xyz, wxyz quaternion)
      ``41:48``    insertion: the socket (xyz, wxyz quaternion); transfer cube: zeros
      ===========  ===================================================================

      The recipes' policies leave qvel out (``model.observation_ranges``, see
      :class:`~autospeed_rl.modules.StateNormalizer`): under position servos it reads back
      the last command's tracking error, out of distribution as soon as a policy errs or runs
      faster than its demonstrations.

    - ``("next", "reward")`` ``[1]``: ACT's staged reward in ``{0, ..., 4}`` (gym_aloha's
      ``get_reward``; what each value means per task: :data:`REWARD_LEVELS`).
    - ``"success"`` ``[1]``: reward 4. It is an observation, not a done key; the episode
      terminates on success when ``end_on_success`` and is truncated after ``max_steps``.
    - ``"task"`` ``[1]`` (long): ``task_id``.
    - ``"tracking_error"`` ``[14]`` float32: after a step, its action minus the joint
      positions reached (the observation's ``0:14``, in the action's units): how far the
      servos lag their targets (the action as commanded: a target beyond a joint's range
      counts in full). 0 at reset, where the servos start on their targets.
      :meth:`tracking` reads the arm joints' mean.
    - ``("pixels", camera)`` ``[3, h, w]`` uint8 for each of ``camera``, only when
      ``pixels=True``: rendered straight at ``size`` (ACT's 480 x 640 by default) by a
      :class:`~autospeed_rl.envs.cameras.CameraRenderer` (headless: ``MUJOCO_GL=egl``).
      The scene's cameras: ``top``, ``angle``, ``front_close``, ``left_pillar``,
      ``right_pillar``, ``left_wrist``, ``right_wrist``.
    - Seeding: :meth:`set_seed` seeds a numpy Generator from which each reset draws the object
      placement (:func:`sample_object_poses`, ACT's ranges); an env is seeded with 0 when
      built. Equal seeds give equal placements, and the rest is deterministic.

    - A simulation that diverges (MuJoCo's bad-acceleration warning, e.g. under violent
      random targets) terminates the episode with reward 0 rather than raising.

    High gain: AutoSpeed evaluates fast chunks under a stiff controller, or a speed-up only
    turns into tracking lag. The scene's arm servos (kp 800, 1600, 800, 10, 50, 20 from waist
    to wrist rotate, no damping, 30 to 60 N m of dry friction per joint) lag a moving target.
    ``high_gain=True`` multiplies every arm servo's ``kp`` and its bias ``-kp`` (so that it
    stays the position servo ``kp (target - q)``) by :data:`HIGH_GAIN_FACTOR` = 3, keeping
    the force limits; the grippers are unchanged. Measured tracking error, mean over the
    twelve arm joints, of a ramp on all of them from the start pose (elbows down, the others
    up; mean over the last 0.25 s of 0.5 s; in brackets the worst joint):

    ==========  ===============  ===============  ===============
    ramp        default          x3 (high gain)   x5
    ==========  ===============  ===============  ===============
    0.5 rad/s   0.019 (0.055)    0.004 (0.013)    0.003 (0.004)
    1.0 rad/s   0.023 (0.051)    0.003 (0.006)    0.005 (0.007)
    2.0 rad/s   0.032 (0.055)    0.010 (0.015)    0.011 (0.023)
    ==========  ===============  ===============  ===============

    x10 is worse than x3 (0.007, 0.011, 0.024 rad): without damping the stiffest servos near
    the stability limit of the 2 ms step and ring, so x3 keeps a margin. A replayed scripted
    demonstration (recorded under the default gains) is tracked within 0.0020 rad instead of
    0.0069 rad (mean over 5 episodes per task), and its replay still succeeds on 14 of 16
    seeds. No NaN nor MuJoCo warning over the scripted episodes at x3, x5 and x10.

    Args:
        task: ``"transfer_cube"`` or ``"insertion"`` (:data:`ALOHA_TASKS`).

    Keyword Args:
        high_gain: stiffer arm servos (above). Defaults to False.
        max_steps: truncation. Defaults to 400 (ACT's episode length).
        end_on_success: terminate at success. Defaults to True.
        pixels: also return camera images. Defaults to False.
        camera: the camera, or cameras, whose images are returned. Defaults to ``"top"``.
        size: the images' ``(height, width)``. Defaults to ``(480, 640)``.
        render_quality: ``"full"`` or ``"fast"`` (without shadows, reflections and
            multisampling, the most costly parts of a frame on a software OpenGL; see
            :class:`~autospeed_rl.envs.cameras.CameraRenderer`). Defaults to ``"full"``.
        task_id: the integer written as ``"task"``. Defaults to 0.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = AlohaEnv("transfer_cube")
        >>> check_env_specs(env)
        >>> _ = env.set_seed(0)
        >>> def hold(td):  # keep the start pose: command the current joint positions
        ...     return td.set("action", td["observation"][..., :14])
        >>> rollout = env.rollout(5, hold)
        >>> rollout["next", "observation"].shape, rollout["next", "reward"].shape
        (torch.Size([5, 48]), torch.Size([5, 1]))
        >>> aloha_stage("transfer_cube", rollout["observation"]).tolist()
        [0, 0, 0, 0, 0]
    """

    #: Control steps per second.
    fps = 50
    #: The meaning of each reward value, per task (:data:`REWARD_LEVELS`).
    reward_levels = REWARD_LEVELS

    @staticmethod
    def stage(task: str, observations: torch.Tensor) -> torch.Tensor:
        """``[...]``: the stage of ALOHA states (:func:`aloha_stage`)."""
        return aloha_stage(task, observations)

    @staticmethod
    def hand(observation: torch.Tensor) -> torch.Tensor:
        """``[..., 2, 3]``: the two pinch points (:func:`pinch_positions`)."""
        return pinch_positions(observation)

    @staticmethod
    def tracking(tracking_error: torch.Tensor) -> torch.Tensor:
        """``[...]``: the mean ``|tracking_error|`` ``[..., 14]`` over the twelve arm joints,
        in radians (the grippers, stopped by what they grasp, left out)."""
        return tracking_error[..., ARM_JOINTS].abs().mean(-1)

    def __init__(
        self,
        task: str,
        *,
        high_gain: bool = False,
        max_steps: int = 400,
        end_on_success: bool = True,
        pixels: bool = False,
        camera: str | Sequence[str] = "top",
        size: tuple[int, int] = (480, 640),
        render_quality: str = "full",
        task_id: int = 0,
    ) -> None:
        from dm_control import mujoco
        from gym_aloha.constants import DT

        model_path, task_class = _task_parts(task)
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}.")
        super().__init__(batch_size=torch.Size([]))
        self.task, self.task_id, self.high_gain = task, int(task_id), bool(high_gain)
        self.max_steps, self.end_on_success = int(max_steps), bool(end_on_success)
        self.physics = mujoco.Physics.from_xml_path(str(model_path))
        self._task_model = task_class()
        self._substeps = round(DT / self.physics.model.opt.timestep)
        if high_gain:
            model = self.physics.model
            model.actuator_gainprm[_ARM_ACTUATORS, 0] *= HIGH_GAIN_FACTOR
            model.actuator_biasprm[_ARM_ACTUATORS, 1] *= HIGH_GAIN_FACTOR
        self._rng = np.random.default_rng(0)
        self._steps = 0

        joint_range = self.physics.model.jnt_range
        low = np.concatenate([joint_range[0:6, 0], [0.0], joint_range[8:14, 0], [0.0]])
        high = np.concatenate([joint_range[0:6, 1], [1.0], joint_range[8:14, 1], [1.0]])
        self.action_spec = Bounded(
            torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        )
        observation = Composite(
            observation=Unbounded(shape=(OBS_DIM,)),
            task=Unbounded(shape=(1,), dtype=torch.int64),
            success=Categorical(2, shape=(1,), dtype=torch.bool),
            tracking_error=Unbounded(shape=self.action_spec.shape),
        )
        self.observation_spec = observation
        if pixels:
            self._add_cameras(
                self.physics.model.ptr, self.physics.data.ptr, camera, size, render_quality
            )
        self.reward_spec = Unbounded(shape=(1,))
        self.full_done_spec = done_spec()

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _observe(self, success: bool, action: np.ndarray | None) -> dict:
        """The observations after ``action`` (None: at reset, the servos on their targets)."""
        observation = observation_of(self._task_model, self.physics)
        joints = observation[QPOS]
        lag = np.zeros_like(joints) if action is None else action - joints
        values = {
            "observation": torch.as_tensor(observation, dtype=torch.float32),
            "task": torch.tensor([self.task_id]),
            "success": torch.tensor([success]),
            "tracking_error": torch.as_tensor(lag, dtype=torch.float32),
        }
        return {**values, **self._images()}

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        from gym_aloha.tasks.sim import BOX_POSE

        # gym_aloha's tasks read the placement from this module-level slot on reset.
        BOX_POSE[0] = sample_object_poses(self.task, self._rng)
        self._task_model.initialize_episode(self.physics)
        self._steps = 0
        false = torch.zeros(1, dtype=torch.bool)
        return TensorDict(
            {**self._observe(False, None), "done": false, "terminated": false, "truncated": false},
            batch_size=[],
        ).clone()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        from dm_control.rl.control import PhysicsError

        self._task_model.before_step(action, self.physics)
        try:
            self.physics.step(self._substeps)
            diverged = False
        except PhysicsError:  # MuJoCo has reset the state: the episode cannot go on
            diverged = True
        self._steps += 1
        reward = 0 if diverged else self._task_model.get_reward(self.physics)
        success = reward == self._task_model.max_reward
        terminated = (success and self.end_on_success) or diverged
        truncated = self._steps >= self.max_steps
        return TensorDict(
            {
                **self._observe(success, action),
                "reward": torch.tensor([float(reward)]),
                "done": torch.tensor([terminated or truncated]),
                "terminated": torch.tensor([terminated]),
                "truncated": torch.tensor([truncated]),
            },
            batch_size=[],
        )


def pinch_positions(observation: torch.Tensor) -> torch.Tensor:
    """``[..., 2, 3]``: the left and the right pinch point of ALOHA states ``[..., 48]``."""
    return torch.stack([observation[..., LEFT_PINCH], observation[..., RIGHT_PINCH]], dim=-2)


def aloha_stage(task: str, observation: torch.Tensor) -> torch.Tensor:
    """``[...]`` long: the stage of ALOHA states ``[..., 48]``, 1 near contact, 0 free motion.

    Read off the observation alone (pinch points and object poses, see :class:`AlohaEnv`),
    with ``r = STAGE_RADIUS`` = 0.06 m and ``LIFTED_Z`` = 0.05 m:

    - transfer cube: 1 while the right gripper is within ``r`` of the cube and the cube is
      still on the table (grasping it), or the left gripper is within ``r`` of the cube (the
      hand-over); carrying the lifted cube in the right hand alone is free motion;
    - insertion: 1 while a gripper is within ``r`` of its object (right: peg, left: socket)
      and that object is on the table, or both are lifted and their centres are closer than
      ``MATING_DISTANCE`` = 0.2 m (the insertion).
    """
    if task not in ALOHA_TASKS:
        raise ValueError(f"unknown ALOHA task {task!r}; choose one of {ALOHA_TASKS}.")
    left, right = observation[..., LEFT_PINCH], observation[..., RIGHT_PINCH]
    a, b = observation[..., OBJECT_A][..., :3], observation[..., OBJECT_B][..., :3]
    a_low, b_low = a[..., 2] < LIFTED_Z, b[..., 2] < LIFTED_Z
    near_a = (right - a).norm(dim=-1) < STAGE_RADIUS
    if task == "transfer_cube":
        stage = (near_a & a_low) | ((left - a).norm(dim=-1) < STAGE_RADIUS)
    else:
        near_b = (left - b).norm(dim=-1) < STAGE_RADIUS
        mating = ~a_low & ~b_low & ((a - b).norm(dim=-1) < MATING_DISTANCE)
        stage = (near_a & a_low) | (near_b & b_low) | mating
    return stage.long()
