"""ALOHA demonstrations from scripted experts, at full speed or human-paced, on disk.

The experts are ACT's (Zhao et al., 2023): end-effector waypoints per arm (mocap position,
wxyz quaternion, normalised gripper), linearly interpolated between waypoints and executed
in gym_aloha's end-effector model, where each gripper is welded to a mocap body. The joint
trajectory that results is recorded as the action, step ``t`` commanding the 12 arm joint
positions the end-effector simulation reached after step ``t`` and the normalised gripper
command of step ``t``; the joint-position :class:`AlohaEnv`, from the same placement,
executes each step's action as it is made (the two simulations run in lockstep) and records
the observations. Only episodes whose replay succeeds (reward 4) are kept.

Insertion is closed loop where ACT's expert is open loop: the position servos of the
joint-space arm sag and lag the end-effector model's joints by millimetres, which is the
peg's clearance in the socket (8 mm a side), so ACT's expert, aiming where the socket
should be, can push the peg against the socket's rim (docs/aloha.md, "The scripted
experts"). From the "insert" segment on, each step moves the right (peg) arm's target by
``-align_gain`` times the peg's offset from the socket's axis in the joint-space
simulation, by at most ``ALIGN_LIMIT`` per axis in all: an integral controller on the error
that matters (``align_gain=0``: ACT's expert).

The grasps can be raised (``grasp_lift``, m, at most ``MAX_GRASP_LIFT``): ACT's insertion
grasp closes the fingers 3 cm below the peg's and the socket's centres, where in the
joint-space arm the finger links stop about half a millimetre above where they touch the
table; a policy that reaches a millimetre lower presses them on it, and the table's friction
keeps them from closing (docs/aloha.md, "Why Insertion fails: the grasp height"). Transfer
cube's grasp closes 1.5 cm below the cube's centre, 0.5 cm above its bottom.

Pace models:

- ``"none"``: ACT's schedule (transfer cube 400 steps, insertion 400 steps);
- ``"human"``: the duration of each segment between consecutive waypoints is divided by a
  random pace, uniform in ``[pace_min, contact_pace_max]`` for the contact segments
  (grasps, hand-over, insertion) and in ``[free_pace_min, 1]`` for free motion (so contact
  is slower, and unevenly so). The experts follow the same waypoints on the stretched
  clock; both arms share the segment boundaries, which keeps them coordinated.

Each step records its ``segment`` (index in the task's schedule), its ``stage`` (1 in a
contact segment, 0 in free motion) and its ``pace``. An episode ends ``SUCCESS_HOLD`` = 10
steps after the replay first reaches reward 4 (the expert keeps moving meanwhile), or at the
end of its schedule: evaluation ends at success too, and what happens after it (ACT's
full-length episodes) teaches nothing about speed. A human-paced schedule is longer than
400 steps; its episode limit is ``max_steps`` times its total stretch, recorded in
``meta["max_episode_steps"]`` (the longest) for evaluation. ``oversample`` > 1 resamples
each demonstration that many times as finely (:func:`~autospeed_rl.data.oversample`; the
``horizon`` column keeps the 50 Hz limit); evaluating a policy trained on it needs an env at
that rate, so :func:`~autospeed_rl.makers.make_eval_env` refuses it.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping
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
from autospeed_rl.data.storage import reuse_collection, write_demonstrations
from autospeed_rl.envs.aloha import (
    ALOHA_TASKS,
    OBJECT_A,
    OBJECT_B,
    AlohaEnv,
    sample_object_poses,
)
from autospeed_rl.envs.cameras import check_cameras, render_options
from autospeed_rl.keys import PIXELS_KEY
from autospeed_rl.locks import folder_lock

__all__ = [
    "SCHEDULES",
    "SUCCESS_HOLD",
    "AlohaDemoSettings",
    "AlohaExpertPolicy",
    "ScriptedExpert",
    "collect_aloha",
    "record_episode",
    "segment_paces",
]

PACE_MODELS = ("none", "human")
# The mocap welds' constraint impedance: gym_aloha's 0.25 lets the joints' dry friction (30 to
# 60 N m) hold the grippers 5 to 10 cm behind their targets, and grasps miss; 0.9 to 0.95 is
# MuJoCo's default.
WELD_IMPEDANCE = (0.9, 0.95)
# The forearm rolls' range in the expert's model. With the wrist straight the forearm roll and
# the wrist rotation are aligned, and the welds can slide the arm onto the mirror solution
# (forearm rolled by pi, wrist angle negated, wrist rotated by -pi), which aims the grasp
# past the object and which the joint-space replay cannot follow; a narrower range forbids it.
FOREARM_ROLL_RANGE = (-1.2, 1.2)
_FOREARM_ROLLS = [3, 11]
#: Steps kept after the first success.
SUCCESS_HOLD = 10
#: The insertion schedule's segment from which the peg is aligned with the socket: "insert",
#: which starts with the peg and socket facing each other 20 cm apart (before it, in transit,
#: their offset is the motion still planned, not an error).
ALIGN_FROM_SEGMENT = 4
#: The largest move of the peg arm's target, per axis (m): the sag it corrects is a few mm,
#: and once the peg bears on the socket's rim or walls the offset stops answering to the
#: target, so an unbounded integral would wind up.
ALIGN_LIMIT = 0.01
#: The most the grasps can be raised (m): insertion's would then close at the peg's and the
#: socket's centres, transfer cube's 0.5 cm below the top of its 4 cm cube.
MAX_GRASP_LIFT = 0.03

#: Per task: the waypoint times (steps at full speed, ACT's) that bound the segments, and
#: whether each segment is a contact segment (either arm grasping, handing over or inserting).
SCHEDULES = {
    "transfer_cube": (
        (0, 90, 100, 130, 170, 200, 220, 260, 310, 360, 400),
        # right: approach, descend, descend, close, lift, to meet, wait (left approaches),
        # hand-over, both move apart, stay
        (False, True, True, True, False, False, True, True, False, False),
    ),
    "insertion": (
        (0, 120, 170, 220, 285, 340, 400),
        # both: approach, descend, close, to meet, insert, stay
        (False, True, True, False, True, False),
    ),
}


@dataclass(frozen=True)
class AlohaDemoSettings:
    """Everything that determines an ALOHA demonstration set (equal settings reuse it).

    ``cameras`` (none by default) are recorded at ``image_size`` and ``render_quality``
    (:class:`~autospeed_rl.envs.cameras.CameraRenderer`). ``align_gain``: the insertion
    expert's feedback on the peg's offset from the socket's axis, per step (0: ACT's open
    loop; see the module's docstring). ``grasp_lift``: how far above ACT's the grasps close
    (m, in ``[0, MAX_GRASP_LIFT]``; 0: ACT's).
    """

    tasks: tuple[str, ...]
    num_demos: int = 50
    pace_model: str = "none"
    pace_min: float = 0.3
    contact_pace_max: float = 0.6
    free_pace_min: float = 0.7
    seed: int = 0
    max_steps: int = 400
    oversample: int = 1
    cameras: tuple[str, ...] = ()
    image_size: tuple[int, int] = (480, 640)
    render_quality: str = "full"
    align_gain: float = 0.05
    grasp_lift: float = 0.0

    #: What a collection that does not record a setting was made with (it was written
    #: before the setting existed): ACT's open-loop insertion expert and ACT's grasps.
    UNRECORDED: ClassVar[Mapping[str, float]] = MappingProxyType(
        {"align_gain": 0.0, "grasp_lift": 0.0}
    )

    def __post_init__(self) -> None:
        check_cameras(self.cameras, self.image_size, self.render_quality)
        unknown = [task for task in self.tasks if task not in ALOHA_TASKS]
        if unknown:
            raise ValueError(f"unknown ALOHA tasks {unknown}; choose among {ALOHA_TASKS}.")
        if self.pace_model not in PACE_MODELS:
            raise ValueError(f"pace_model must be one of {PACE_MODELS}, got {self.pace_model!r}.")
        if not 0 < self.pace_min <= self.contact_pace_max <= self.free_pace_min <= 1:
            raise ValueError(
                "need 0 < pace_min <= contact_pace_max <= free_pace_min <= 1 (contact segments "
                f"slower than free ones), got {self.pace_min}, {self.contact_pace_max}, "
                f"{self.free_pace_min}."
            )
        if self.num_demos < 1 or not self.tasks:
            raise ValueError("need at least one task and one demonstration per task.")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {self.max_steps}.")
        if int(self.oversample) != self.oversample or self.oversample < 1:
            raise ValueError(f"oversample must be an integer >= 1, got {self.oversample}.")
        if not (math.isfinite(self.align_gain) and 0 <= self.align_gain <= 1):
            raise ValueError(f"align_gain must lie in [0, 1], got {self.align_gain}.")
        if not (math.isfinite(self.grasp_lift) and 0 <= self.grasp_lift <= MAX_GRASP_LIFT):
            raise ValueError(
                f"grasp_lift must lie in [0, {MAX_GRASP_LIFT}] (m), got {self.grasp_lift}."
            )

    def to_dict(self) -> dict:
        """The settings as recorded in meta.json (a collection written before a setting
        existed lacks it: :attr:`UNRECORDED`)."""
        return camera_settings({**asdict(self), "tasks": list(self.tasks)})

    @classmethod
    def grasp_lift_of(cls, meta: dict) -> float:
        """The ``grasp_lift`` a dataset's ``meta.json`` was collected with (ACT's grasps, 0,
        for a collection that records none: collected before it existed, or imported)."""
        return float({**cls.UNRECORDED, **(meta.get("settings") or {})}["grasp_lift"])

    @classmethod
    def from_config(cls, cfg) -> AlohaDemoSettings:
        """The settings of a recipe config (``env.tasks``, ``data.*``, ``seed``)."""
        return cls(
            tasks=tuple(cfg.env.tasks),
            num_demos=cfg.data.num_demos,
            pace_model=cfg.data.pace_model,
            pace_min=cfg.data.pace_min,
            contact_pace_max=cfg.data.contact_pace_max,
            free_pace_min=cfg.data.free_pace_min,
            seed=cfg.seed,
            max_steps=cfg.data.max_steps,
            oversample=cfg.data.oversample,
            grasp_lift=cfg.data.grasp_lift,
            cameras=tuple(cfg.data.cameras),
            render_quality=cfg.data.render_quality,
            **image_size_of(cfg),
        )


def segment_paces(settings: AlohaDemoSettings, task: str, rng: np.random.Generator) -> np.ndarray:
    """``[segments]``: the pace of each segment of ``task``'s schedule (1 for pace "none")."""
    contact = np.asarray(SCHEDULES[task][1])
    if settings.pace_model == "none":
        return np.ones(contact.shape)
    slow = rng.uniform(settings.pace_min, settings.contact_pace_max, contact.shape)
    free = rng.uniform(settings.free_pace_min, 1.0, contact.shape)
    return np.where(contact, slow, free)


def _quat(axis, degrees: float) -> np.ndarray:
    """``[4]`` wxyz: the rotation by ``degrees`` about ``axis``."""
    half = math.radians(degrees) / 2
    return np.concatenate([[math.cos(half)], math.sin(half) * np.asarray(axis, dtype=float)])


def _waypoints(
    task: str,
    objects: np.ndarray,
    start_left: np.ndarray,
    start_right: np.ndarray,
    grasp_lift: float,
):
    """Per arm, ``{time: [xyz (3), wxyz (4), gripper (1)]}`` (ACT's scripted waypoints, the
    grasps ``grasp_lift`` higher)."""
    grasp = np.array([0.0, 0.0, grasp_lift])

    def pose(xyz, quat, gripper):
        return np.concatenate([xyz, quat, [gripper]])

    # ACT's orientations are relative to the identity, its start mocap orientation (both
    # grippers level, pointing at each other): pitched down by 60 degrees to pick.
    identity = np.array([1.0, 0.0, 0.0, 0.0])
    pitch_down = _quat([0, 1, 0], -60)
    if task == "transfer_cube":
        cube = objects[:3]
        meet = np.array([0.0, 0.5, 0.25])
        meet_left = _quat([1, 0, 0], 90)  # the left gripper rolled to face the right one
        left = {
            0: pose(start_left[:3], start_left[3:], 0),
            100: pose(meet + [-0.1, 0, -0.02], meet_left, 1),
            260: pose(meet + [0.02, 0, -0.02], meet_left, 1),
            310: pose(meet + [0.02, 0, -0.02], meet_left, 0),
            360: pose(meet + [-0.1, 0, -0.02], identity, 0),
            400: pose(meet + [-0.1, 0, -0.02], identity, 0),
        }
        right = {
            0: pose(start_right[:3], start_right[3:], 0),
            90: pose(cube + [0, 0, 0.08], pitch_down, 1),
            130: pose(cube + [0, 0, -0.015] + grasp, pitch_down, 1),
            170: pose(cube + [0, 0, -0.015] + grasp, pitch_down, 0),
            200: pose(meet + [0.05, 0, 0], pitch_down, 0),
            220: pose(meet, pitch_down, 0),
            310: pose(meet, pitch_down, 1),
            360: pose(meet + [0.1, 0, 0], pitch_down, 1),
            400: pose(meet + [0.1, 0, 0], pitch_down, 1),
        }
        return left, right
    peg, socket = objects[:3], objects[7:10]
    pitch_down_left = _quat([0, 1, 0], 60)
    meet = np.array([0.0, 0.5, 0.15])
    lift_right = 0.00715  # ACT's offset: the peg's axis meets the socket's

    def arm(start, obj, quat, meet_far, meet_near):
        return {
            0: pose(start[:3], start[3:], 0),
            120: pose(obj + [0, 0, 0.08], quat, 1),
            170: pose(obj + [0, 0, -0.03] + grasp, quat, 1),
            220: pose(obj + [0, 0, -0.03] + grasp, quat, 0),
            285: pose(meet_far, quat, 0),
            340: pose(meet_near, quat, 0),
            400: pose(meet_near, quat, 0),
        }

    left = arm(start_left, socket, pitch_down_left, meet + [-0.1, 0, 0], meet + [-0.05, 0, 0])
    right = arm(
        start_right,
        peg,
        pitch_down,
        meet + [0.1, 0, lift_right],
        meet + [0.05, 0, lift_right],
    )
    return left, right


def _interpolate(waypoints: dict, time: float) -> np.ndarray:
    """The waypoint pose at ``time``, linear between waypoints (quaternions too, as ACT)."""
    times = np.array(sorted(waypoints))
    k = int(np.clip(np.searchsorted(times, time, side="right") - 1, 0, len(times) - 2))
    t0, t1 = times[k], times[k + 1]
    frac = float(np.clip((time - t0) / (t1 - t0), 0.0, 1.0))
    return waypoints[t0] + (waypoints[t1] - waypoints[t0]) * frac


class ScriptedExpert:
    """ACT's scripted expert for ``task`` on a clock stretched segment by segment.

    ``paces`` ``[segments]`` (see :data:`SCHEDULES`): segment ``k`` of nominal duration
    ``d_k`` steps lasts ``round(d_k / paces[k])`` steps. :meth:`__call__` gives the
    end-effector action ``[16]`` (left xyz, wxyz, gripper, then right) at a step; the
    grasps close ``grasp_lift`` above ACT's.
    """

    def __init__(
        self,
        task: str,
        objects: np.ndarray,
        start_left: np.ndarray,
        start_right: np.ndarray,
        paces: np.ndarray,
        grasp_lift: float = AlohaDemoSettings.grasp_lift,
    ) -> None:
        bounds, self.contact = SCHEDULES[task]
        self.left, self.right = _waypoints(task, objects, start_left, start_right, grasp_lift)
        self.nominal = np.asarray(bounds, dtype=float)
        durations = np.maximum(np.round(np.diff(self.nominal) / paces), 1).astype(int)
        self.starts = np.concatenate([[0], np.cumsum(durations)])
        self.paces = np.asarray(paces, dtype=float)
        self.length = int(self.starts[-1])

    def segment(self, step: int) -> int:
        """The schedule segment that ``step`` falls in."""
        return int(
            np.clip(np.searchsorted(self.starts, step, side="right") - 1, 0, len(self.paces) - 1)
        )

    def __call__(self, step: int) -> np.ndarray:
        k = self.segment(step)
        frac = (step - self.starts[k]) / (self.starts[k + 1] - self.starts[k])
        time = self.nominal[k] + frac * (self.nominal[k + 1] - self.nominal[k])
        return np.concatenate([_interpolate(self.left, time), _interpolate(self.right, time)])


def _end_effector_physics(task: str):
    """gym_aloha's end-effector (mocap) model and task for ``task``."""
    from dm_control import mujoco
    from gym_aloha.constants import ASSETS_DIR
    from gym_aloha.tasks.sim_end_effector import (
        InsertionEndEffectorTask,
        TransferCubeEndEffectorTask,
    )

    path = ASSETS_DIR / f"bimanual_viperx_end_effector_{task}.xml"
    task_class = (
        TransferCubeEndEffectorTask if task == "transfer_cube" else InsertionEndEffectorTask
    )
    physics = mujoco.Physics.from_xml_path(str(path))
    physics.model.eq_solimp[:, :2] = WELD_IMPEDANCE
    physics.model.jnt_range[_FOREARM_ROLLS] = FOREARM_ROLL_RANGE
    return physics, task_class()


def _consistent_mocap(physics) -> list[np.ndarray]:
    """Per arm ``[7]``: the mocap pose (xyz, wxyz) that the weld holds at the current pose.

    A weld without ``relpose`` keeps the gripper link where it is relative to its mocap body
    in the reference pose qpos0 (13.5 cm behind it: the mocap marks a point between the
    fingertips), so gym_aloha's start mocap poses, which sit on the gripper links, would
    jerk both arms forward at the first step; these do not.
    """
    import mujoco

    poses = []
    for i, side in enumerate(("left", "right")):
        relative_pos, relative_quat = physics.model.eq_data[i, 3:6], physics.model.eq_data[i, 6:10]
        gripper = physics.named.data.xquat[f"vx300s_{side}/gripper_link"]
        inverse, quat, offset = np.empty(4), np.empty(4), np.empty(3)
        mujoco.mju_negQuat(inverse, relative_quat)
        mujoco.mju_mulQuat(quat, gripper, inverse)
        mujoco.mju_rotVecQuat(offset, relative_pos, quat)
        xyz = physics.named.data.xpos[f"vx300s_{side}/gripper_link"] - offset
        physics.data.mocap_pos[i], physics.data.mocap_quat[i] = xyz, quat
        poses.append(np.concatenate([xyz, quat]))
    physics.forward()
    return poses


class _JointTargets:
    """The expert of ``task`` run in the end-effector model from the placement ``objects``
    (``[7]`` or ``[14]``, as :func:`sample_object_poses`), one step at a time: :meth:`step`
    gives the ``[14]`` action of the next step (the arm joint positions after it and the
    normalised gripper commands of it). ``settings`` give its ``grasp_lift`` and
    ``align_gain``: for insertion with ``align_gain > 0`` the peg arm's target follows the
    peg's offset from the socket's axis in the joint-space simulation from the "insert"
    segment on (the module's docstring)."""

    def __init__(
        self,
        task: str,
        objects: np.ndarray,
        paces: np.ndarray,
        settings: AlohaDemoSettings,
        ee_model=None,
    ) -> None:
        from gym_aloha.constants import DT

        physics, ee_task = ee_model if ee_model is not None else _end_effector_physics(task)
        with physics.reset_context():
            ee_task.initialize_robots(physics)
            physics.data.qpos[16 : 16 + objects.shape[0]] = objects
        start = _consistent_mocap(physics)
        self.expert = ScriptedExpert(task, objects, start[0], start[1], paces, settings.grasp_lift)
        self.physics, self.ee_task = physics, ee_task
        self.substeps = round(DT / physics.model.opt.timestep)
        self.align_gain = settings.align_gain
        aligned = task == "insertion" and self.align_gain > 0
        self.align_from = int(self.expert.starts[ALIGN_FROM_SEGMENT]) if aligned else None
        self.right_offset = np.zeros(3)
        self.steps = 0

    def step(self, objects: np.ndarray) -> np.ndarray:
        """The next step's action, given the joint-space simulation's objects now (``[7]``
        or ``[14]``: ``qpos[16:]``, or the observation's ``34:48``; insertion's alignment
        reads them)."""
        from gym_aloha.constants import normalize_puppet_gripper_position

        step, self.steps = self.steps, self.steps + 1
        if self.align_from is not None and step >= self.align_from:
            self.right_offset = np.clip(
                self.right_offset - self.align_gain * _peg_offset(objects),
                -ALIGN_LIMIT,
                ALIGN_LIMIT,
            )
        target = self.expert(step)
        target[8:11] += self.right_offset
        self.ee_task.before_step(target, self.physics)
        self.physics.step(self.substeps)
        qpos = self.physics.data.qpos
        # the finger servos' targets, as ACT: the finger positions lag them
        grippers = normalize_puppet_gripper_position(self.physics.data.ctrl[[0, 2]])
        return np.concatenate([qpos[0:6], grippers[:1], qpos[8:14], grippers[1:]])


def _peg_offset(objects: np.ndarray) -> np.ndarray:
    """``[3]``: the peg's centre's offset from the socket's axis (their x axes), in m, of an
    insertion simulation's objects ``[14]`` (the peg, then the socket: xyz + wxyz each)."""
    w, x, y, z = objects[10:14]
    axis = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
    offset = objects[0:3] - objects[7:10]
    return offset - (offset @ axis) * axis


class AlohaExpertPolicy:
    """The collector's scripted expert as a policy for :class:`AlohaEnv` rollouts, on ACT's
    schedule (pace ``"none"``): the fastest motion the demonstrations stretch, a reference
    row in the compare's report.

    Each episode's first step (``"is_init"`` True, as :class:`~torchrl.envs.InitTracker`
    writes it) plans from the placement that the observation shows (its object poses,
    ``34:48``); each call then executes one step of the plan as :func:`record_episode`
    does, insertion's alignment reading the observed peg and socket. Reads
    ``"observation"`` ``[48]`` and ``"is_init"`` ``[1]`` of an unbatched env; writes
    ``"action"`` ``[14]``.

    Args:
        task: ``"transfer_cube"`` or ``"insertion"``.

    Keyword Args:
        align_gain: insertion's alignment (:class:`AlohaDemoSettings`). Defaults to the
            collector's.
        grasp_lift: how far above ACT's the grasps close (:class:`AlohaDemoSettings`; the
            collection's, for the reference row of a policy trained on it). Defaults to
            ACT's grasps.

    Examples:
        >>> from torchrl.envs import InitTracker, TransformedEnv
        >>> env = TransformedEnv(AlohaEnv("transfer_cube"), InitTracker())
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(400, AlohaExpertPolicy("transfer_cube"))
        >>> bool(rollout["next", "success"].any())
        True
    """

    def __init__(
        self,
        task: str,
        *,
        align_gain: float = AlohaDemoSettings.align_gain,
        grasp_lift: float = AlohaDemoSettings.grasp_lift,
    ) -> None:
        if task not in ALOHA_TASKS:
            raise ValueError(f"unknown ALOHA task {task!r}; choose one of {ALOHA_TASKS}.")
        self.task = task
        #: the collector's settings of this expert (which check both values)
        self.settings = AlohaDemoSettings((task,), align_gain=align_gain, grasp_lift=grasp_lift)
        self._paces = np.ones(len(SCHEDULES[task][1]))  # pace "none": ACT's schedule
        self._ee_model = _end_effector_physics(task)  # kept: loading the model costs more
        # the objects' free joints follow the 16 arm joints: 7 (cube) or 14 (peg, socket)
        self._object_width = self._ee_model[0].data.qpos.shape[0] - 16
        self._targets: _JointTargets | None = None

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_size:
            raise ValueError(
                f"{type(self).__name__} plays an unbatched env, got batch_size "
                f"{tuple(tensordict.batch_size)}."
            )
        is_init = tensordict.get("is_init", None)
        if is_init is None:
            raise KeyError(
                f"{type(self).__name__} needs 'is_init' to know when an episode starts: wrap "
                "the env in TransformedEnv(env, InitTracker())."
            )
        objects = tensordict["observation"][OBJECT_A.start : OBJECT_B.stop].double().numpy()
        if bool(is_init):
            self._targets = _JointTargets(
                self.task,
                objects[: self._object_width],
                self._paces,
                self.settings,
                self._ee_model,
            )
        elif self._targets is None:
            raise RuntimeError(
                f"{type(self).__name__}: the first step of a rollout must have is_init True."
            )
        action = self._targets.step(objects)
        return tensordict.set("action", torch.as_tensor(action, dtype=torch.float32))


def record_episode(
    task: str,
    seed: int,
    settings: AlohaDemoSettings,
    *,
    task_id: int = 0,
    high_gain: bool = False,
    ee_model=None,
) -> TensorDict | None:
    """One demonstration ``[steps]`` (the columns of :func:`collect_aloha`), or None if the
    joint-space replay does not succeed. ``seed`` fixes the placement and the paces."""
    paces = segment_paces(settings, task, np.random.default_rng([seed, 1]))
    objects = sample_object_poses(task, np.random.default_rng(seed))
    targets = _JointTargets(task, objects, paces, settings, ee_model)
    expert = targets.expert
    horizon = math.ceil(settings.max_steps * expert.length / SCHEDULES[task][0][-1])
    env = AlohaEnv(
        task,
        max_steps=horizon,
        end_on_success=False,
        task_id=task_id,
        high_gain=high_gain,
        **render_options(settings.cameras, settings.image_size, settings.render_quality),
    )
    try:
        env.set_seed(seed)
        td = env.reset()
        observations, frames, actions, successes, first = [], [], [], [], None
        for step in range(min(horizon, expert.length)):
            observations.append(td["observation"])
            if settings.cameras:
                frames.append(td[PIXELS_KEY])
            actions.append(targets.step(env.physics.data.qpos[16:30]))
            td["action"] = torch.as_tensor(actions[-1], dtype=torch.float32)
            td = env.step(td)
            successes.append(bool(td["next", "success"]))
            if first is None and successes[-1]:
                first = step
            if first is not None and step >= first + SUCCESS_HOLD:
                break
            td = td["next"]
    finally:
        env.close()  # its cameras' OpenGL context
    if first is None:
        return None
    length = len(observations)
    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    segments = [expert.segment(step) for step in range(length)]
    images = {PIXELS_KEY: torch.stack(frames)} if frames else {}
    return TensorDict(
        {
            **images,
            "observation": torch.stack(observations),
            "action": torch.as_tensor(np.stack(actions), dtype=torch.float32),
            "task": torch.full((length, 1), task_id),
            "step": torch.arange(length),
            "seed": torch.full((length,), seed),
            "segment": torch.as_tensor(segments),
            "stage": torch.as_tensor([int(expert.contact[k]) for k in segments]),
            "pace": torch.as_tensor(paces[segments], dtype=torch.float32),
            "horizon": torch.full((length,), horizon),
            ("next", "done"): done,
            ("next", "success"): torch.as_tensor(successes).unsqueeze(-1),
        },
        batch_size=[length],
    )


def collect_aloha(
    settings: AlohaDemoSettings, out_dir: str | Path, *, progress: bool = True
) -> Path:
    """Collects ``num_demos`` successful demonstrations per task into ``out_dir``.

    ``out_dir/buffer`` holds one row per step: ``observation`` [48] (the replay's, layout in
    :class:`AlohaEnv`), ``action`` [14] (absolute joint targets), ``task`` [1], ``episode``,
    ``step``, ``seed`` (the episode's placement seed: ``set_seed(seed)`` then ``reset()``
    recreates it), ``segment``, ``stage``, ``pace``, ``horizon`` (the episode's step limit),
    ``("next", "done")`` [1] (True on each episode's last step), ``("next", "success")``
    [1] and, for each of ``settings.cameras``, its frame ``("pixels", camera)`` uint8
    [3, h, w] at ``settings.image_size``.
    ``out_dir/meta.json`` holds the settings, ``attempts`` and ``successes`` per task,
    the action kinds and bounds (the joint ranges, grippers ``[0, 1]``), ``fps`` 50 and
    ``max_episode_steps``. A task whose expert cannot reach ``num_demos`` successes in
    ``MAX_ATTEMPTS_PER_DEMO num_demos`` attempts (:mod:`~autospeed_rl.data.scripted`) is an
    error. A rerun with equal settings returns the existing data; see
    :func:`~autospeed_rl.data.storage.reuse_collection` for the folders it refuses.
    """
    out_dir = Path(out_dir)
    with folder_lock(out_dir, "an ALOHA collection"):  # from the check to the write
        if reuse_collection(out_dir, "aloha", settings.to_dict(), unrecorded=settings.UNRECORDED):
            return out_dir

        @contextlib.contextmanager
        def make_recorder(task_id: int, task: str):
            ee_model = _end_effector_physics(task)  # renders nothing: nothing to close
            yield lambda seed: record_episode(
                task, seed, settings, task_id=task_id, ee_model=ee_model
            )

        data, counts = collect_successes(settings, make_recorder, progress=progress)
        spec = AlohaEnv(settings.tasks[0]).action_spec
        meta = {
            "source": "aloha",
            "settings": settings.to_dict(),
            **counts,
            "tasks": list(settings.tasks),
            "action_kinds": ["absolute"] * 14,
            "action_low": spec.space.low.tolist(),
            "action_high": spec.space.high.tolist(),
            "fps": AlohaEnv.fps * settings.oversample,
            "oversample": settings.oversample,
            **camera_meta(settings),
            "max_episode_steps": int(data["horizon"].max()),
        }
        return write_demonstrations(data, meta, out_dir)
