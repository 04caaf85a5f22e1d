"""The pieces the recipes compose: training data, policies, the training loop, evaluation.

A *method* is ``"vanilla"`` (ratios ``[1.0]``, executed with ACT's temporal ensembling) or
``"autospeed"`` (the configured ratio set and ratio head, executed with NTA): one code path
with two settings, so that the comparison is fair. Every function reads the same omegaconf
config (see ``recipes/configs/*.yaml``): ``data.source`` says where the demonstrations come
from (``"metaworld"`` or ``"aloha"``: collected by the scripted experts; ``"imported"``:
already in ``data.dir``, e.g. from ``recipes/import_data.py``) and ``env.name`` which
simulator evaluates the policies (``"metaworld"``, ``"aloha"``, or ``"none"`` for data of a
real robot).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import ActionChunkTransform, Transform
from torchrl.record.loggers import CSVLogger
from tqdm import tqdm

from autospeed_rl.config import DATA_SOURCES, ENVS, METHODS, config_of
from autospeed_rl.data import load_demonstrations
from autospeed_rl.eval import EpisodeResult, evaluate
from autospeed_rl.keys import RATIO_KEY
from autospeed_rl.modules import (
    ACTChunkPolicy,
    RatioHead,
    make_chunk_policy,
    observation_stats,
)
from autospeed_rl.objectives import AutoSpeedLoss, AutoSpeedSchedule
from autospeed_rl.spec import SpeedSpec
from autospeed_rl.transforms import NonlinearTemporalAggregation, SpeedCandidates, TemporalEnsemble

__all__ = [
    "build_policy",
    "episode_probes",
    "eval_seeds",
    "evaluate_checkpoint",
    "evaluate_expert",
    "load_checkpoint",
    "make_eval_env",
    "observation_dims",
    "prepare_demonstrations",
    "speed_spec",
    "train",
    "training_buffer",
]


def prepare_demonstrations(cfg: DictConfig) -> tuple[TensorDict, dict]:
    """The rows and meta.json of ``data.dir``, collected first for a scripted source."""
    source = cfg.data.source
    if source == "metaworld":
        from autospeed_rl.data import DemoSettings, collect_metaworld

        collect_metaworld(DemoSettings.from_config(cfg), cfg.data.dir, progress=cfg.progress)
    elif source == "aloha":
        from autospeed_rl.data.aloha_demos import AlohaDemoSettings, collect_aloha

        collect_aloha(AlohaDemoSettings.from_config(cfg), cfg.data.dir, progress=cfg.progress)
    elif source != "imported":
        raise ValueError(f"data.source must be one of {DATA_SOURCES}, got {source!r}.")
    return load_demonstrations(cfg.data.dir)


def episode_probes(cfg: DictConfig, task: str) -> dict:
    """What traces an episode of ``task`` in the simulator of ``env.name``.

    The keyword arguments of :func:`~autospeed_rl.eval.evaluate`: ``stage_fn`` maps a rollout
    to the stage (0 free motion, 1 near contact) of each step, ``hand_fn`` a tensordict of
    observations to the hand positions (Meta-World's hand, ALOHA's two pinch points).
    """
    name = cfg.env.name
    if name == "metaworld":
        from autospeed_rl.data.metaworld_demos import contact_stage, hand_position

        def stage_fn(rollout):
            return contact_stage(rollout["observation"]).tolist()

        def hand_fn(td):
            return hand_position(td["observation"])

    elif name == "aloha":
        from autospeed_rl.envs.aloha import aloha_stage, pinch_positions

        def stage_fn(rollout):
            return aloha_stage(task, rollout["observation"]).tolist()

        def hand_fn(td):
            return pinch_positions(td["observation"])

    elif name == "none":
        raise ValueError(
            "env.name is 'none' (demonstrations of a real robot): there is no simulator to "
            "evaluate in; evaluate on the robot, or set env.name to a simulator."
        )
    else:
        raise ValueError(f"env.name must be one of {ENVS}, got {name!r}.")
    return {"stage_fn": stage_fn, "hand_fn": hand_fn}


def make_eval_env(cfg: DictConfig, meta: dict, task_id: int):
    """The simulator of ``env.name`` for task ``task_id`` of ``meta``, and its probes.

    The probes are :func:`episode_probes`. The env must run at the data's rate and observe
    what the data recorded: a policy trained on 2x-oversampled demonstrations, say, would
    otherwise move at half speed, so a mismatch is an error rather than a quietly wrong
    evaluation.
    """
    name = cfg.env.name
    task = meta["tasks"][task_id]
    probes = episode_probes(cfg, task)
    if name == "metaworld":
        from autospeed_rl.envs.metaworld import MetaWorldEnv

        env, fps = MetaWorldEnv(task, task_id=task_id, max_steps=cfg.eval.max_steps), 80
    else:
        from autospeed_rl.envs.aloha import AlohaEnv

        high_gain = cfg.env.high_gain
        env = AlohaEnv(task, task_id=task_id, max_steps=cfg.eval.max_steps, high_gain=high_gain)
        fps = 50
    obs_dim = env.observation_spec["observation"].shape[-1]
    if obs_dim != meta["obs_dim"] or fps != meta["fps"]:
        raise ValueError(
            f"the {name} env for {task!r} observes {obs_dim} dims at {fps} Hz but the "
            f"demonstrations recorded {meta['obs_dim']} dims at {meta['fps']} Hz "
            f"(oversample={meta.get('oversample', 1)})."
        )
    return env, probes


def speed_spec(cfg: DictConfig, meta: dict, method: str) -> SpeedSpec:
    """The :class:`~autospeed_rl.spec.SpeedSpec` of ``method`` on a dataset: ``model.horizon``,
    ``autospeed.w``, the dataset's action layout and the ratios (vanilla: ``[1.0]``;
    AutoSpeed: ``autospeed.ratios``)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}.")
    ratios = [1.0] if method == "vanilla" else list(cfg.autospeed.ratios)
    return SpeedSpec.from_meta(meta, ratios=ratios, horizon=cfg.model.horizon, w=cfg.autospeed.w)


def training_buffer(rows: TensorDict, spec: SpeedSpec, batch_size: int) -> TensorDictReplayBuffer:
    """Demonstration steps with their future windows; sampling yields the M candidates.

    The windows are gathered once over the whole flat dataset: ``ActionChunkTransform``
    cuts them at the episode ends that ``("next", "done")`` marks, so no window crosses
    into the next episode.
    """
    candidates = SpeedCandidates.from_spec(spec)
    # "stage" is only known for scripted demonstrations; it is kept for diagnostics.
    kept = [key for key in ("observation", "task", "stage") if key in rows.keys()]
    flat = rows.select(*kept, "action", ("next", "done")).unsqueeze(0)
    windowed = ActionChunkTransform(candidates.window_length)(flat).squeeze(0)
    data = windowed.select(*kept, ("vla_action", "chunk"), "action_is_pad").contiguous()
    return TensorDictReplayBuffer(
        storage=TensorStorage(data),
        sampler=RandomSampler(),
        batch_size=batch_size,
        transform=candidates,
    )


def observation_dims(cfg: DictConfig, obs_dim: int) -> list[int] | None:
    """The state dims the policy reads: ``model.observation_ranges`` expanded (None: all).

    ``model.observation_ranges`` is a list of half-open ``[start, stop)`` ranges of the
    ``obs_dim`` state dims, e.g. ``[[0, 14], [28, 48]]``: ALOHA's state without its joint
    velocities.
    """
    ranges = cfg.model.observation_ranges
    if ranges is None:
        return None
    dims = []
    for item in ranges:
        pair = list(item) if OmegaConf.is_list(item) or isinstance(item, list) else []
        if (
            len(pair) != 2
            or not all(isinstance(i, int) and not isinstance(i, bool) for i in pair)
            or not 0 <= pair[0] < pair[1] <= obs_dim
        ):
            raise ValueError(
                f"model.observation_ranges: each entry must be [start, stop) with "
                f"0 <= start < stop <= obs_dim={obs_dim}, got {item!r}."
            )
        dims.extend(range(pair[0], pair[1]))
    if len(set(dims)) != len(dims):
        raise ValueError(f"model.observation_ranges overlap: {OmegaConf.to_container(ranges)}.")
    return dims


def build_policy(
    cfg: DictConfig, meta: dict, spec: SpeedSpec, obs_loc=None, obs_scale=None
) -> tuple[torch.nn.Module, RatioHead | None]:
    """The chunk policy of ``cfg.model`` and, for more than one ratio, its ratio head.

    ``model.head``: ``"mlp"``, ``"diffusion"`` or ``"flow"`` (a :class:`ChunkPolicy`), or
    ``"act"`` (an :class:`ACTChunkPolicy` of the sizes in ``model.act``). Either reads the
    state dims of :func:`observation_dims`.
    """
    obs_dims = observation_dims(cfg, meta["obs_dim"])
    if cfg.model.head == "act":
        policy = ACTChunkPolicy(
            meta["obs_dim"],
            spec.action_dim,
            spec.horizon,
            task_count=len(meta["tasks"]),
            obs_loc=obs_loc,
            obs_scale=obs_scale,
            obs_dims=obs_dims,
            **OmegaConf.to_container(cfg.model.act),
        )
    else:
        policy = make_chunk_policy(
            meta["obs_dim"],
            spec.action_dim,
            spec.horizon,
            head=cfg.model.head,
            num_steps=cfg.model.num_steps,
            task_count=len(meta["tasks"]),
            hidden=cfg.model.hidden,
            feature_dim=cfg.model.feature_dim,
            trunk_cells=tuple(cfg.model.trunk_cells),
            obs_loc=obs_loc,
            obs_scale=obs_scale,
            obs_dims=obs_dims,
        )
    ratio_head = RatioHead(policy.feature_dim, spec.ratios) if len(spec.ratios) > 1 else None
    return policy, ratio_head


def train(cfg: DictConfig, method: str, rows: TensorDict, meta: dict, out_dir: str | Path) -> Path:
    """Trains ``method`` on the demonstrations; returns the checkpoint's path.

    Resumable: a checkpoint already in ``out_dir`` is continued from its step (and returned
    as it is when complete). Metrics go to a torchrl CSV logger under ``out_dir/logs``.
    ``train.init_from`` (a checkpoint path) starts a new run from that run's policy weights
    (e.g. AutoSpeed fine-tuned from vanilla) with a fresh ratio head and optimiser.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    checkpoint_path = out_dir / "checkpoint.pt"
    spec = speed_spec(cfg, meta, method)
    torch.manual_seed(cfg.seed)
    loc, scale = observation_stats(rows["observation"])
    policy, ratio_head = build_policy(cfg, meta, spec, loc, scale)
    loss_fn = AutoSpeedLoss.from_spec(
        policy,
        ratio_head,
        spec,
        ratio_coef=cfg.autospeed.ratio_coef,
        ratio_detach=cfg.autospeed.ratio_detach,
        error_space=cfg.autospeed.error_space,
    )
    optimizer = torch.optim.AdamW(loss_fn.parameters(), lr=cfg.train.lr, weight_decay=1e-4)
    generative = policy.is_generative and len(spec.ratios) > 1
    schedule = AutoSpeedSchedule(
        cfg.train.steps,
        average=cfg.autospeed.average if generative else 0.0,
        follow=cfg.autospeed.follow if generative and ratio_head is not None else 0.0,
    )
    start = 0
    init_from = cfg.train.init_from
    if init_from and not checkpoint_path.exists():
        # fine-tuning: the policy's weights of another run (e.g. vanilla), a fresh ratio head
        weights = torch.load(init_from, weights_only=True)["loss"]
        policy_weights = {k: v for k, v in weights.items() if k.startswith("policy_params.")}
        try:
            missing, _ = loss_fn.load_state_dict(policy_weights, strict=False)
        except RuntimeError as error:  # a tensor of another shape
            missing = [str(error)]
        if any(not k.startswith("ratio_head_params.") and k != "ratios" for k in missing):
            raise ValueError(
                f"train.init_from={init_from}: its policy does not match this config's "
                f"(model.*): {missing[:3]}"
            )
    if checkpoint_path.exists():
        state = torch.load(checkpoint_path, weights_only=True)
        saved = state.get("spec")
        if saved != spec.to_dict():
            raise ValueError(
                f"{checkpoint_path} was trained with the speed spec {saved} but this config "
                f"and dataset give {spec.to_dict()}: use another out_dir, or the run's own "
                "settings to resume it."
            )
        loss_fn.load_state_dict(state["loss"])
        optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        torch.set_rng_state(state["rng"])
        start = state["step"]
    buffer = training_buffer(rows, spec, cfg.train.batch_size)
    logger = CSVLogger(exp_name=method, log_dir=str(out_dir / "logs"))
    bar = tqdm(range(start, cfg.train.steps), desc=f"train {method}", disable=not cfg.progress)
    began = time.perf_counter()
    for step in bar:
        schedule.step(loss_fn)
        losses = loss_fn(buffer.sample())
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        if step % cfg.train.log_every == 0 or step == cfg.train.steps - 1:
            metrics = {k: float(v.detach()) for k, v in losses.items() if v.numel() == 1}
            for name, value in metrics.items():
                logger.log_scalar(name, value, step=step)
            bar.set_postfix(
                loss=f"{metrics['loss_policy']:.4f}", ratio=f"{metrics['selected_ratio_mean']:.2f}"
            )
        if (step + 1) % cfg.train.checkpoint_every == 0 or step == cfg.train.steps - 1:
            _save(checkpoint_path, loss_fn, optimizer, schedule, step + 1, cfg, method, meta, spec)
    if start < cfg.train.steps:  # a complete checkpoint keeps the time of the run that made it
        (out_dir / "train_time.json").write_text(
            json.dumps({"seconds": time.perf_counter() - began, "steps": cfg.train.steps - start})
        )
    return checkpoint_path


def _save(path, loss_fn, optimizer, schedule, step, cfg, method, meta, spec) -> None:
    """Writes the checkpoint atomically (a temporary file renamed over the old one)."""
    state = {
        "loss": loss_fn.state_dict(),
        "optimizer": optimizer.state_dict(),
        "schedule": schedule.state_dict(),
        "rng": torch.get_rng_state(),
        "step": step,
        "method": method,
        "config": OmegaConf.to_container(cfg, resolve=True),
        "meta": meta,
        "spec": spec.to_dict(),
    }
    partial = path.with_suffix(".tmp")
    torch.save(state, partial)
    partial.replace(path)


def load_checkpoint(path: str | Path) -> tuple[torch.nn.Module, RatioHead | None, dict]:
    """The trained policy and ratio head of a checkpoint (``torch.load(weights_only=True)``),
    built from the config and the :class:`~autospeed_rl.spec.SpeedSpec` it was trained with."""
    state = torch.load(path, weights_only=True)
    if "spec" not in state:
        raise ValueError(f"{path} holds no speed spec: it was written before SpeedSpec; retrain.")
    spec = SpeedSpec.from_dict(state["spec"])
    policy, ratio_head = build_policy(config_of(state["config"]), state["meta"], spec)
    loss_fn = AutoSpeedLoss.from_spec(policy, ratio_head, spec)
    loss_fn.load_state_dict(state["loss"])
    return policy, ratio_head, state


def eval_seeds(cfg: DictConfig, task_id: int) -> list[int]:
    """Task ``task_id``'s episode seeds: ``eval.seed + 1000 task_id + i``, ``i < eval.episodes``.

    The same for every method, and distinct across tasks, so that episodes pair up by seed.
    """
    return [cfg.eval.seed + 1000 * task_id + i for i in range(cfg.eval.episodes)]


def evaluate_expert(
    cfg: DictConfig, meta: dict, *, progress: bool = True
) -> dict[str, list[EpisodeResult]] | None:
    """The scripted expert at full speed on the evaluation seeds: the limit of the speed-up.

    Meta-World only (:class:`~autospeed_rl.data.metaworld_demos.ScriptedExpert`); None for
    the other simulators, whose experts are not closed-loop policies.
    """
    if cfg.env.name != "metaworld":
        return None
    from autospeed_rl.data.metaworld_demos import ScriptedExpert

    return _evaluate_tasks(cfg, meta, "expert", ScriptedExpert, progress=progress)


def evaluate_checkpoint(
    cfg: DictConfig, checkpoint: str | Path, *, progress: bool = True
) -> dict[str, list[EpisodeResult]]:
    """Episodes of each task through TE (vanilla) or NTA.

    ``execution.window`` (None: every chunk that covers the step) bounds how many control
    steps of chunks are aggregated; 1 executes the newest chunk's first step alone (for
    vanilla, the first action of each chunk; for AutoSpeed, its first ``r``-step increment).
    Each task runs the seeds of :func:`eval_seeds`; the env is :func:`make_eval_env`'s.
    AutoSpeed's execution options: ``execution.ratio_rule`` (``"argmax"``, the paper's;
    ``"expected"``; ``"quantile"`` with ``execution.ratio_quantile``: how the ratio head's
    output is read, see :func:`~autospeed_rl.modules.ratio_from_logits`) and
    ``execution.max_speed_change`` (NTA's bound on the executed speed's change per step;
    null: unbounded). ``model.horizon`` must be the checkpoint's: the aggregation runs the
    chunks the policy was trained to predict.
    """
    policy, ratio_head, state = load_checkpoint(checkpoint)
    meta, method, spec = state["meta"], state["method"], SpeedSpec.from_dict(state["spec"])
    if cfg.model.horizon != spec.horizon:
        raise ValueError(
            f"model.horizon={cfg.model.horizon} but {checkpoint} was trained with "
            f"model.horizon={spec.horizon}: evaluate it with its own."
        )
    if ratio_head is not None:
        ratio_head.set_rule(
            cfg.execution.ratio_rule,
            cfg.execution.ratio_quantile,
        )
    actor = TensorDictSequential(policy, ratio_head) if ratio_head is not None else policy
    actor.eval()
    window = cfg.execution.window

    def execution():
        if method == "vanilla" and window is None:
            return TemporalEnsemble(spec.horizon, decay=cfg.execution.decay)
        return NonlinearTemporalAggregation.from_spec(
            spec,
            decay=cfg.execution.decay,
            window=window,
            ratio_key=None if method == "vanilla" else RATIO_KEY,
            max_speed_change=cfg.execution.max_speed_change,
        )

    return _evaluate_tasks(
        cfg, meta, method, lambda task: actor, execution=execution, progress=progress
    )


def _evaluate_tasks(
    cfg: DictConfig,
    meta: dict,
    label: str,
    policy_for: Callable[[str], Callable],
    *,
    execution: Callable[[], Transform] | None = None,
    progress: bool,
) -> dict[str, list[EpisodeResult]]:
    """``{task: episodes}``: ``policy_for(task)`` on :func:`eval_seeds` in :func:`make_eval_env`,
    through a fresh ``execution()`` transform per task when given."""
    results = {}
    for task_id, task in enumerate(meta["tasks"]):
        env, probes = make_eval_env(cfg, meta, task_id)
        if execution is not None:
            env = TransformedEnv(env, execution())
        results[task] = evaluate(
            env,
            policy_for(task),
            eval_seeds(cfg, task_id),
            max_steps=cfg.eval.max_steps,
            progress_bar=progress,
            description=f"eval {label} {task}",
            **probes,
        )
    return results
