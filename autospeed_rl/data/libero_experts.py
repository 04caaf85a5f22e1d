"""Scripted experts for LIBERO-10, closed loop over the simulator's privileged state.

No LIBERO package ships a scripted expert. Each expert here is a plan of skills for one task;
a skill is a generator of actions that reads, at every step, where the bodies, sites and
joints of the scene are, so that it follows an object that moves (a mug that swings in the
grasp, a box pushed by a finger) rather than replaying a fixed path:

- **move**: the hand's grip site towards a point, ``a[:3] = clip(gain (p* - p), -1, 1)``
  (robosuite's ``OSC_POSE`` reads 1 as a 5 cm step), its yaw held at a target
  (``a[5] = clip(4 (yaw* - yaw), -1, 1)``); done within a tolerance, or when the hand has moved
  less than 1 mm over 15 steps within 3 cm of the point (it is in contact: a finger on a rim,
  the fingertips on the table);
- **grip**: the gripper command (absolute, -1 open, 1 closed) held until the gripper has
  followed it for some steps (robosuite moves the fingers' command at a fixed rate towards
  the action's sign; an operator's command may take a while to change sign);
- **pick**: above a grasp point, down to it, close, lift; **place**: the *held object*
  (not the hand) over a target body or region, down to a height over it, open, up;
- **turn the knob**: grasp the stove knob's bar and turn the wrist until the hinge reads on.

Each skill keeps its own time in *expert steps*: a step that an operator executes at a pace
``p`` (:func:`~autospeed_rl.data.metaworld_demos.record_episode`, which passes it) counts as
``p`` of one, so a skill's step limit and its stall window mean the same motion at any pace.
At full speed (the pace 1 of a policy's call) an expert step is a control step.

The grasps are chosen per object from its collision geometry: a can or a box at its origin
(the fingers close along the world's y axis, across the box's short side); a mug by the
rim on the side away from its handle; a moka pot by its handle, the hand turned so that
the fingers close across it. Tasks with an expert: :data:`LIBERO_EXPERT_TASKS` (the others
were tried, docs/libero.md says why they are left out). The experts run at full speed;
:func:`~autospeed_rl.data.libero_demos.collect_libero` records them human-paced.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator

import numpy as np
import torch
from tensordict import TensorDictBase

from autospeed_rl.envs.libero import LIBERO_10, LiberoEnv

__all__ = ["LIBERO_EXPERT_TASKS", "LiberoExpert"]

# ---- the skills' constants (metres, steps) --------------------------------------------------
GRIP_SITE = "gripper0_grip_site"
MOVE_GAIN = 12.0  # action per metre of error: saturates beyond 8 cm
YAW_GAIN = 4.0  # rotation action per radian of yaw error
MOVE_LIMIT = 150  # expert steps a move may take before the plan goes on
STALL_WINDOW, STALL_MOTION, STALL_RADIUS = 15, 0.001, 0.03
CLOSE_STEPS, OPEN_STEPS = 12, 8
APPROACH = 0.10  # above a grasp point before descending to it
RETREAT = 0.08  # at least this far up after a release
DROPPED = 0.20  # a held object this far from the hand is lost: the plan stops
MUG_RADIUS = 0.046  # LIBERO's mugs' cup, from their collision geometry
KNOB_ON = 0.8  # turn the knob to this angle (LIBERO's stove is on from 0.5 rad)


Point = Callable[[], np.ndarray]


class LiberoExpert:
    """The scripted expert of one LIBERO-10 task in a :class:`~autospeed_rl.envs.libero.LiberoEnv`.

    Reads ``"observation"`` (only to know the env's state is current) and writes ``"action"``
    ``[7]``: the plan's next action, computed from the simulator's state. A new episode
    (the env's :attr:`~autospeed_rl.envs.libero.LiberoEnv.steps` at 0) starts the plan again;
    once the plan is done, or a held object is lost, the expert holds still with the gripper
    open, so an episode it fails ends at the env's ``max_steps``.

    Args:
        env: the env of one of :data:`LIBERO_EXPERT_TASKS` (``env.task``).

    Examples:
        >>> env = LiberoEnv(LIBERO_10[7], max_steps=300)  # doctest: +SKIP
        >>> env.set_seed(0)  # doctest: +SKIP
        >>> env.rollout(300, LiberoExpert(env))["next", "success"][-1].item()  # doctest: +SKIP
        True
    """

    def __init__(self, env: LiberoEnv) -> None:
        if env.task not in _PLANS:
            tasks = [LIBERO_10.index(task) for task in LIBERO_EXPERT_TASKS]
            raise ValueError(
                f"no scripted expert for {env.task!r}; the LIBERO-10 tasks with one are "
                f"{tasks} (LIBERO_EXPERT_TASKS)."
            )
        self.env = env
        self._actions: Iterator[np.ndarray] = iter(())
        self._clock = self._pace = 0.0

    # ---- the policy ------------------------------------------------------------------------
    def reset(self) -> None:
        """Starts the plan from the env's current state (after its reset)."""
        self._yaw0 = self._hand_yaw()
        self._clock = self._pace = 0.0
        self._actions = self._plan()

    def action(self, observation: np.ndarray | None = None, pace: float = 1.0) -> np.ndarray:
        """``[7]`` float64: the next action of the plan (holding still once it is done).

        The state is read from the simulator, not from ``observation``; ``pace`` is the
        fraction of the action that will be executed (the expert's clock advances by it once
        the step is taken).
        """
        self._clock += self._pace  # the step just taken
        self._pace = float(pace)
        return next(self._actions, _hold())

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.env.steps == 0:
            self.reset()
        return tensordict.set("action", torch.as_tensor(self.action(), dtype=torch.float32))

    def _plan(self) -> Iterator[np.ndarray]:
        for skill, *args in _PLANS[self.env.task]:
            try:
                yield from getattr(self, skill)(*args)
            except _Dropped:
                return

    # ---- the state -------------------------------------------------------------------------
    @property
    def _model(self):
        return self.env.unwrapped.sim.model._model

    @property
    def _data(self):
        return self.env.unwrapped.sim.data._data

    def _id(self, kind: str, name: str) -> int:
        """The id of the ``kind`` (``"body"``, ``"site"``, ``"joint"``) named ``name``."""
        import mujoco

        kind_id = getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}")
        index = mujoco.mj_name2id(self._model, kind_id, name)
        if index < 0:
            raise ValueError(f"{self.env.task!r}: no {kind} named {name!r}.")
        return index

    def _body(self, name: str) -> np.ndarray:
        """An object's position (its ``<name>_main`` body, LiberoEnv's objects' origin)."""
        return self._data.xpos[self._id("body", f"{name}_main")].copy()

    def _site(self, name: str) -> np.ndarray:
        return self._data.site_xpos[self._id("site", name)].copy()

    def _reference(self, name: str) -> np.ndarray:
        """Where a place puts the held object: a region (a site) or an object (its body)."""
        return self._site(name) if name.endswith(("_region", "_site")) else self._body(name)

    def _joint(self, name: str) -> float:
        joint = self._id("joint", name)
        return float(self._data.qpos[self._model.jnt_qposadr[joint]])

    def _hand(self) -> np.ndarray:
        return self._site(GRIP_SITE)

    def _gripper_state(self) -> float:
        """robosuite's command to the fingers, -1 open to 1 closed: it moves at a fixed rate
        towards the sign of the action's gripper command."""
        return float(self.env.unwrapped.robots[0].gripper.current_action[1])

    def _hand_yaw(self) -> float:
        frame = self._data.site_xmat[self._id("site", GRIP_SITE)]
        return float(np.arctan2(frame[3], frame[0]))

    def _geometry(self, name: str) -> np.ndarray:
        """``[G, 3]``: the centres of an object's collision geoms (its bodies' tree)."""
        model, data = self._model, self._data
        root = model.body_rootid[self._id("body", f"{name}_main")]
        geoms = [
            g
            for g in range(model.ngeom)
            if model.body_rootid[model.geom_bodyid[g]] == root
            and model.geom_contype[g] + model.geom_conaffinity[g] > 0
        ]
        offsets = [data.geom_xmat[g].reshape(3, 3) @ model.geom_aabb[g, :3] for g in geoms]
        return data.geom_xpos[geoms] + np.stack(offsets)

    # ---- the skills ------------------------------------------------------------------------
    def move(
        self,
        target: Point,
        gripper: float,
        *,
        tolerance: float = 0.01,
        gain: float = MOVE_GAIN,
        yaw: float | None = None,
    ) -> Iterator[np.ndarray]:
        """The grip site to ``target()`` (read every step), the yaw held at ``yaw`` (None: the
        episode's first; then the move does not wait for it)."""
        start, trail = self._clock, deque()  # (expert step, hand) over the stall window
        while self._clock - start < MOVE_LIMIT:
            hand = self._hand()
            trail.append((self._clock, hand))
            while len(trail) > 1 and trail[1][0] <= self._clock - STALL_WINDOW:
                trail.popleft()
            error = target() - hand
            goal = self._yaw0 if yaw is None else yaw
            turn = float(np.angle(np.exp(1j * (goal - self._hand_yaw()))))
            if np.linalg.norm(error) < tolerance and (yaw is None or abs(turn) < 0.1):
                return
            then, before = trail[0]
            stalled = (
                then <= self._clock - STALL_WINDOW
                and np.linalg.norm(hand - before) < STALL_MOTION
                and np.linalg.norm(error) < STALL_RADIUS
            )
            if stalled:  # in contact near the target
                return
            action = _hold(gripper)
            action[:3] = np.clip(gain * error, -1, 1)
            action[5] = np.clip(YAW_GAIN * turn, -1, 1)
            yield action

    def grip(self, gripper: float, steps: int) -> Iterator[np.ndarray]:
        """The command ``gripper`` until the gripper has followed it for ``steps`` steps
        (control steps: robosuite closes the fingers at its own rate)."""
        followed = 0
        while followed < steps:
            before = self._gripper_state()
            yield _hold(gripper)
            after = self._gripper_state()
            followed += (after - before) * gripper > 0 or after == gripper

    def pick(self, name: str, grasp: str = "origin", dz: float = 0.0, lift: float = 0.22):
        """Grasps ``name`` at its ``grasp`` point (:meth:`_grasp`) ``dz`` higher, and lifts it
        ``lift`` above where it stood."""
        point, yaw = self._grasp(name, grasp)
        at = lambda: self._grasp(name, grasp)[0] + [0, 0, dz]  # noqa: E731 (the object may move)
        yield from self.move(lambda: at() + [0, 0, APPROACH], -1, tolerance=0.02, yaw=yaw)
        yield from self.move(at, -1, tolerance=0.008, yaw=yaw)
        yield from self.grip(1, CLOSE_STEPS)
        self._held, self._offset = name, self._hand() - self._body(name)
        self._carry = self._body(name)[2] + lift
        yield from self.move(
            lambda: self._hand() * [1, 1, 0] + [0, 0, self._carry + self._offset[2]],
            1,
            tolerance=0.03,
        )

    def place(self, target: str, above: float, xy: tuple[float, float] = (0.0, 0.0)):
        """The held object's origin over ``target``'s reference (shifted by ``xy``), at the
        carrying height, then down to ``above`` over it; opens and goes up. The hand is
        steered by where the object is, not where it was grasped: a held object swings."""

        def hand_at(height: float) -> np.ndarray:
            held = self._body(self._held)
            if np.linalg.norm(held - self._hand()) > DROPPED:
                raise _Dropped(self._held)
            return self._hand() + self._reference(target) + [xy[0], xy[1], height] - held

        cruise = max(self._carry, self._reference(target)[2] + above) - self._reference(target)[2]
        yield from self.move(lambda: hand_at(cruise), 1, tolerance=0.02)
        yield from self.move(lambda: hand_at(above), 1, tolerance=0.01)
        yield from self.grip(-1, OPEN_STEPS)
        hand = self._hand()
        up = max(hand[2] + RETREAT, self._carry + self._offset[2])
        yield from self.move(lambda: hand * [1, 1, 0] + [0, 0, up], -1, tolerance=0.02, gain=8.0)

    def turn_knob(self, stove: str):
        """Grasps the stove knob's bar (turned as the knob is) and turns the wrist until the
        hinge reads :data:`KNOB_ON`; nothing if the stove is on already."""
        joint = f"{stove}_button"
        if self._joint(joint) >= KNOB_ON:
            return
        knob = self._id("body", joint)
        at = lambda: self._data.xpos[knob] + [0, 0, 0.03]  # noqa: E731
        bar = self._yaw0 + self._joint(joint)
        yield from self.move(lambda: at() + [0, 0, APPROACH], -1, tolerance=0.02, yaw=bar)
        yield from self.move(at, -1, tolerance=0.008, yaw=bar)
        yield from self.grip(1, CLOSE_STEPS)
        start = self._clock
        while self._clock - start < MOVE_LIMIT:
            if self._joint(joint) >= KNOB_ON:
                break
            turn = _hold(1)
            turn[5] = 0.5
            yield turn
        yield from self.grip(-1, OPEN_STEPS)
        yield from self.move(lambda: at() + [0, 0, APPROACH], -1, tolerance=0.02)

    def _grasp(self, name: str, grasp: str) -> tuple[np.ndarray, float | None]:
        """The point the grip site goes to and the hand's yaw (None: the episode's first) for
        a grasp of ``name``: ``"origin"`` (a can, a box), ``"rim"`` (a mug: its cup's top, on
        the side away from the handle, along the fingers' axis), ``"handle"`` (a moka pot:
        the outermost part, as low as the palm clears its top, the fingers across it)."""
        if grasp == "origin":
            return self._body(name), None
        centres = self._geometry(name)
        axis = np.median(centres[:, :2], axis=0)
        radial = centres[:, :2] - axis
        reach = np.linalg.norm(radial, axis=1)
        outermost = int(np.argmax(reach))
        if grasp == "rim":
            side = -np.sign(radial[outermost, 1]) or 1.0
            return np.array([axis[0], axis[1] + side * MUG_RADIUS, centres[:, 2].max()]), None
        if grasp == "handle":
            handle = reach > reach[outermost] - 0.01
            point = centres[outermost].copy()
            point[2] = centres[handle, 2].max() - 0.02
            angle = float(np.arctan2(radial[outermost, 1], radial[outermost, 0]))
            across = (angle + np.pi / 2) % np.pi - np.pi / 2  # the fingers' axis has no sign
            return point, self._yaw0 + across
        raise ValueError(f"grasp must be 'origin', 'rim' or 'handle', got {grasp!r}.")


class _Dropped(Exception):
    """The held object is no longer in the hand."""


def _hold(gripper: float = -1.0) -> np.ndarray:
    action = np.zeros(7)
    action[6] = gripper
    return action


#: The plans, by task: (skill, *arguments) in order.
_PLANS = {
    LIBERO_10[0]: [
        ("pick", "alphabet_soup_1", "origin", 0.02),
        ("place", "basket_1", 0.10),
        ("pick", "tomato_sauce_1", "origin", 0.02),
        ("place", "basket_1", 0.10),
    ],
    LIBERO_10[2]: [
        ("turn_knob", "flat_stove_1"),
        ("pick", "moka_pot_1", "handle"),
        ("place", "flat_stove_1_cook_region", 0.10),
    ],
    LIBERO_10[4]: [
        ("pick", "porcelain_mug_1", "rim", -0.02, 0.12),
        ("place", "plate_1", 0.03),
        ("pick", "white_yellow_mug_1", "rim", -0.02, 0.12),
        ("place", "plate_2", 0.03),
    ],
    LIBERO_10[6]: [
        ("pick", "porcelain_mug_1", "rim", -0.02, 0.12),
        ("place", "plate_1", 0.03),
        ("pick", "chocolate_pudding_1", "origin"),
        ("place", "living_room_table_plate_right_region", 0.05),
    ],
    LIBERO_10[7]: [
        ("pick", "alphabet_soup_1", "origin", 0.02),
        ("place", "basket_1", 0.10),
        ("pick", "cream_cheese_1", "origin"),
        ("place", "basket_1", 0.10),
    ],
}
#: The LIBERO-10 tasks that have a scripted expert, in the benchmark's order.
LIBERO_EXPERT_TASKS = tuple(task for task in LIBERO_10 if task in _PLANS)
