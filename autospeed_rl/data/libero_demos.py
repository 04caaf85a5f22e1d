"""LIBERO demonstrations from the scripted experts, human-paced, on disk.

The LIBERO-10 experts (:class:`~autospeed_rl.data.libero_experts.LiberoExpert`) are slowed by
Meta-World's operator (:class:`~autospeed_rl.data.metaworld_demos.HumanPace`, the same
models and settings, :class:`~autospeed_rl.data.metaworld_demos.DemoSettings`): the arm's six
pose displacements scaled by the pace, the corrective drifts added to its position, the
gripper command lagged. Near contact is LIBERO's stage rule
(:func:`~autospeed_rl.envs.libero.libero_stage`): the hand within ``free_radius`` of an
object of interest that it does not carry. The experts keep their own time at the pace (a
move's step limit, a stall, a grip wait the same motion at any pace), so they solve the task
at any pace, in more steps.

Each demonstration starts from a placement of the objects drawn from the task's BDDL regions
(:class:`~autospeed_rl.envs.libero.LiberoEnv` with ``initial_states="sampled"``), seeded by
its attempt's seed: the distribution the 50 official initial states were drawn from, which
an evaluation uses, so that no demonstration starts where an evaluation episode does.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

from tensordict import TensorDict

from autospeed_rl.data.libero_experts import LIBERO_EXPERT_TASKS, LiberoExpert
from autospeed_rl.data.metaworld_demos import DemoSettings, record_episode
from autospeed_rl.data.scripted import camera_meta, collect_successes
from autospeed_rl.data.storage import delta_dims_of, reuse_collection, write_demonstrations
from autospeed_rl.envs.cameras import render_options
from autospeed_rl.envs.libero import (
    LIBERO_10,
    LiberoEnv,
    libero_contact_distance,
    libero_object_heights,
)
from autospeed_rl.locks import folder_lock

__all__ = ["LIBERO_ACTION_KINDS", "collect_libero", "record_libero_episode"]

#: LIBERO's action: the end effector's position and rotation displacements, the gripper.
LIBERO_ACTION_KINDS = ["delta"] * 6 + ["absolute"]


def collect_libero(settings: DemoSettings, out_dir: str | Path, *, progress: bool = True) -> Path:
    """Collects ``num_demos`` successful demonstrations per task of ``settings.tasks`` (LIBERO
    task names with an expert, :data:`~autospeed_rl.data.libero_experts.LIBERO_EXPERT_TASKS`)
    into ``out_dir``.

    The layout is :func:`~autospeed_rl.data.metaworld_demos.collect_metaworld`'s:
    ``out_dir/buffer`` one row per step (``observation`` [70], ``action`` [7], ``task``,
    ``episode``, ``step``, ``stage``, ``pace``, ``pause``, ``("next", "done")``,
    ``("next", "success")``, the cameras' frames), ``out_dir/meta.json`` the settings, the
    counts, the action kinds (six delta dims, the gripper absolute) and bounds, and ``fps``.
    Written atomically; a rerun with the same settings reuses it, one with other settings
    replaces it (:func:`~autospeed_rl.data.storage.reuse_collection`); a task whose expert
    cannot reach ``num_demos`` successes in the attempts allowed is an error.
    """
    unknown = [task for task in settings.tasks if task not in LIBERO_EXPERT_TASKS]
    if unknown:
        raise ValueError(
            f"no scripted LIBERO expert for the tasks {unknown}; the LIBERO-10 tasks with one "
            f"are {[LIBERO_10.index(task) for task in LIBERO_EXPERT_TASKS]} (LIBERO_EXPERT_TASKS)."
        )
    out_dir = Path(out_dir)
    with folder_lock(out_dir, "a LIBERO collection"):  # from the check to the write
        if reuse_collection(out_dir, "libero", settings.to_dict()):
            return out_dir

        @contextlib.contextmanager
        def make_recorder(task_id: int, task: str):
            env = LiberoEnv(
                task,
                task_id=task_id,
                max_steps=settings.max_steps,
                initial_states="sampled",
                **render_options(settings.cameras, settings.image_size, settings.render_quality),
            )
            expert = LiberoExpert(env)
            try:
                yield lambda seed: record_libero_episode(env, expert, settings, seed)
            finally:
                env.close()

        data, counts = collect_successes(
            settings,
            make_recorder,
            delta_dims=delta_dims_of(LIBERO_ACTION_KINDS),
            progress=progress,
        )
        meta = {
            "source": "libero",
            "settings": settings.to_dict(),
            **counts,
            "tasks": list(settings.tasks),
            "initial_states": "sampled",
            "action_kinds": LIBERO_ACTION_KINDS,
            "action_low": [-1.0] * len(LIBERO_ACTION_KINDS),
            "action_high": [1.0] * len(LIBERO_ACTION_KINDS),
            "fps": LiberoEnv.fps * settings.oversample,
            "oversample": settings.oversample,
            **camera_meta(settings),
        }
        return write_demonstrations(data, meta, out_dir)


def record_libero_episode(
    env: LiberoEnv, expert: LiberoExpert, settings: DemoSettings, seed: int
) -> TensorDict | None:
    """One episode of ``expert`` in ``env`` from the seeded initial state at the pace of
    ``settings``, near contact by LIBERO's rule: the recorded steps, or None if it does not
    succeed within ``settings.max_steps``
    (:func:`~autospeed_rl.data.metaworld_demos.record_episode`)."""
    return record_episode(
        env,
        expert,
        settings,
        seed,
        heights=libero_object_heights,
        distance=libero_contact_distance,
    )
