"""The makers the recipes compose: one recipe config in, one piece out.

As torchrl's sota-implementations keep their makers in a ``utils.py`` beside the scripts, the
recipes (``recipes/train.py``, ``evaluate.py``, ``compare.py``) read top to bottom over these:
the demonstrations of ``data.source``, the speed spec of a method, the policy and ratio head,
the loss, the training buffer, the optimiser and schedule, the evaluation env of
``env.name`` and the execution transform. A *method* is ``"vanilla"`` (ratios ``[1.0]``,
executed with ACT's temporal ensembling), ``"autospeed"`` (the configured ratio set and
ratio head, executed with NTA) or ``"constant"`` (ratios ``[constant.ratio]``, executed as
vanilla): one code path with different settings, so that the comparison is fair.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.envs import EnvBase
from torchrl.envs.transforms import ActionChunkTransform, Transform

from autospeed_rl.config import DATA_SOURCES, ENVS, METHODS
from autospeed_rl.data import load_demonstrations
from autospeed_rl.distributed import ShardSampler
from autospeed_rl.envs.cameras import render_options
from autospeed_rl.keys import CANDIDATES_IS_PAD_KEY, PIXELS_KEY, RATIO_KEY
from autospeed_rl.modules import (
    IMAGENET_STATS,
    ACTChunkPolicy,
    CameraEncoder,
    RatioHead,
    image_stats,
    make_chunk_policy,
    observation_stats,
)
from autospeed_rl.objectives import (
    AutoSpeedLoss,
    AutoSpeedSchedule,
    CandidateOracle,
    ScoreCache,
    episode_moving_average,
    fit_oracle,
    oracle_candidate_errors,
)
from autospeed_rl.spec import SpeedSpec
from autospeed_rl.transforms import NonlinearTemporalAggregation, SpeedCandidates, TemporalEnsemble

__all__ = [
    "camera_options",
    "candidate_bounds",
    "env_class",
    "image_statistics",
    "episode_probes",
    "make_demonstrations",
    "make_eval_env",
    "make_execution",
    "make_loss",
    "make_optimizer",
    "make_policy",
    "make_schedule",
    "make_training_buffer",
    "observation_dims",
    "oracle_errors",
    "policy_cameras",
    "reward_levels",
    "speed_spec",
]


def make_demonstrations(cfg: DictConfig) -> tuple[TensorDict, dict]:
    """The rows and meta.json of ``data.dir``, collected first for a scripted source."""
    if cfg.data.source == "metaworld":
        from autospeed_rl.data import DemoSettings, collect_metaworld

        collect_metaworld(DemoSettings.from_config(cfg), cfg.data.dir, progress=cfg.progress)
    elif cfg.data.source == "aloha":
        from autospeed_rl.data.aloha_demos import AlohaDemoSettings, collect_aloha

        collect_aloha(AlohaDemoSettings.from_config(cfg), cfg.data.dir, progress=cfg.progress)
    elif cfg.data.source == "libero":
        from autospeed_rl.data import DemoSettings
        from autospeed_rl.data.libero_demos import collect_libero

        collect_libero(DemoSettings.from_config(cfg), cfg.data.dir, progress=cfg.progress)
    elif cfg.data.source != "imported":
        raise ValueError(f"data.source must be one of {DATA_SOURCES}, got {cfg.data.source!r}.")
    return load_demonstrations(cfg.data.dir)


def speed_spec(cfg: DictConfig, meta: dict, method: str) -> SpeedSpec:
    """The :class:`~autospeed_rl.spec.SpeedSpec` of ``method`` on a dataset: ``model.horizon``,
    ``autospeed.w``, the dataset's action layout and the ratios (vanilla: ``[1.0]``;
    AutoSpeed: ``autospeed.ratios``; constant: ``[constant.ratio]``, one target per sample,
    the demonstration retimed at that ratio). Only AutoSpeed selects among candidates, so
    only its spec takes ``autospeed.w``: the others keep the spec's default, and a vanilla
    run serves every AutoSpeed variant's comparison, as ``resume_changes`` lets it."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}.")
    ratios = {
        "vanilla": [1.0],
        "autospeed": list(cfg.autospeed.ratios),
        "constant": [float(cfg.constant.ratio)],
        "demospeedup": [1.0],  # trained on the downsampled demonstrations as they are
    }[method]
    style = {"w": cfg.autospeed.w} if method == "autospeed" else {}
    return SpeedSpec.from_meta(meta, ratios=ratios, horizon=cfg.model.horizon, **style)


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


def policy_cameras(cfg: DictConfig, meta: dict) -> dict[str, list[int]]:
    """``{camera: [h, w]}``: the recorded cameras (meta.json's ``cameras``) the policy sees,
    ``model.image.cameras`` of them (``[]``: none, a state-only policy), in that order."""
    recorded = meta.get("cameras", {})
    chosen = cfg.model.image.cameras
    unknown = [name for name in chosen if name not in recorded]
    if unknown or len(set(chosen)) != len(chosen):
        raise ValueError(
            f"model.image.cameras must be distinct cameras the dataset recorded "
            f"({sorted(recorded) or 'none'}), got {list(chosen)}."
        )
    return {name: recorded[name] for name in chosen}


def image_statistics(cfg: DictConfig, rows: TensorDict, meta: dict) -> dict:
    """``{camera: (loc, scale)}`` that :func:`make_policy` normalises each camera the policy
    sees by: its frames' (:func:`~autospeed_rl.modules.image_stats`), or ImageNet's with
    ``model.image.normalize=imagenet``."""
    cameras = policy_cameras(cfg, meta)
    if cfg.model.image.normalize == "imagenet":
        return {name: tuple(map(torch.tensor, IMAGENET_STATS)) for name in cameras}
    return {name: image_stats(rows[PIXELS_KEY, name]) for name in cameras}


def make_policy(
    cfg: DictConfig, meta: dict, spec: SpeedSpec, obs_loc=None, obs_scale=None, camera_stats=None
) -> tuple[torch.nn.Module, RatioHead | None]:
    """The chunk policy of ``cfg.model`` and, for more than one ratio, its ratio head (of
    hidden sizes ``autospeed.ratio_cells``).

    ``model.head``: ``"mlp"``, ``"diffusion"`` or ``"flow"`` (a :class:`ChunkPolicy`), or
    ``"act"`` (an :class:`ACTChunkPolicy` of the sizes in ``model.act``). Either reads the
    state dims of :func:`observation_dims`, normalised by ``obs_loc`` / ``obs_scale``, and
    the cameras of :func:`policy_cameras` through a
    :class:`~autospeed_rl.modules.CameraEncoder` of ``model.image`` normalised by
    ``camera_stats`` (:func:`image_statistics`). ``model.image.weights`` is not read here:
    a new run loads it (``recipes/train.py``), a trained policy has its own weights.
    """
    obs_dims = observation_dims(cfg, meta["obs_dim"])
    cameras = policy_cameras(cfg, meta)
    camera_encoder = None
    if cameras:
        image = cfg.model.image
        camera_encoder = CameraEncoder(
            cameras,
            backbone=image.encoder,
            features=image.features,
            batch_norm=image.batch_norm,
            shift=image.shift,
            stats=camera_stats,
        )
    shared = {
        "task_count": len(meta["tasks"]),
        "obs_loc": obs_loc,
        "obs_scale": obs_scale,
        "obs_dims": obs_dims,
        "camera_encoder": camera_encoder,
    }
    if cfg.model.head == "act":
        policy = ACTChunkPolicy(
            meta["obs_dim"],
            spec.action_dim,
            spec.horizon,
            **shared,
            **OmegaConf.to_container(cfg.model.act),
        )
    else:
        policy = make_chunk_policy(
            meta["obs_dim"],
            spec.action_dim,
            spec.horizon,
            head=cfg.model.head,
            num_steps=cfg.model.num_steps,
            hidden=cfg.model.hidden,
            feature_dim=cfg.model.feature_dim,
            trunk_cells=tuple(cfg.model.trunk_cells),
            **shared,
        )
    if len(spec.ratios) == 1:
        return policy, None
    return policy, RatioHead(
        policy.feature_dim, spec.ratios, num_cells=tuple(cfg.autospeed.ratio_cells)
    )


def make_loss(
    cfg: DictConfig,
    policy: torch.nn.Module,
    ratio_head: RatioHead | None,
    spec: SpeedSpec,
    *,
    num_rows: int | None = None,
    oracle_errors: torch.Tensor | None = None,
) -> AutoSpeedLoss:
    """AutoSpeed's loss of the spec with ``autospeed.ratio_coef``, ``ratio_detach`` and
    ``error_space``; with ``autospeed.rescore_every`` a
    :class:`~autospeed_rl.objectives.ScoreCache` over the ``num_rows`` rows of the
    training buffer, and with ``autospeed.scorer=oracle`` one holding ``oracle_errors``
    ``[num_rows, M]`` (:func:`oracle_errors`) for good, so that the selection reads them
    and never the policy's (a single ratio has nothing to score)."""
    every = cfg.autospeed.rescore_every
    cache = None
    if len(spec.ratios) > 1 and cfg.autospeed.scorer == "oracle":
        if oracle_errors is None or oracle_errors.shape != (num_rows, len(spec.ratios)):
            shape = None if oracle_errors is None else tuple(oracle_errors.shape)
            raise ValueError(
                f"autospeed.scorer=oracle needs the oracle's errors of the {num_rows} rows and "
                f"{len(spec.ratios)} candidates, got {shape}."
            )
        cache = ScoreCache(num_rows, len(spec.ratios), every=None)
        cache.store(torch.arange(num_rows), oracle_errors)
    elif every is not None and len(spec.ratios) > 1:
        if num_rows is None:
            raise ValueError("autospeed.rescore_every needs the training buffer's num_rows.")
        cache = ScoreCache(num_rows, len(spec.ratios), every=every)
    return AutoSpeedLoss.from_spec(
        policy,
        ratio_head,
        spec,
        ratio_coef=cfg.autospeed.ratio_coef,
        ratio_detach=cfg.autospeed.ratio_detach,
        error_space=cfg.autospeed.error_space,
        score_cache=cache,
    )


def oracle_errors(cfg: DictConfig, rows: TensorDict, meta: dict, spec: SpeedSpec) -> torch.Tensor:
    """Each demonstration step's candidate errors ``[N, M]``, by an oracle that never saw its
    episode (``autospeed.scorer=oracle``), in the order of :func:`make_training_buffer`'s rows.

    The episodes are dealt into ``autospeed.oracle_folds`` folds (``episode % folds``); for
    each fold a :class:`~autospeed_rl.objectives.CandidateOracle` (``model.trunk_cells``,
    the state observation and the task) is trained on the other folds' candidates for
    ``train.steps`` steps at ``train.batch_size`` and ``train.lr``, on their errors in
    ``autospeed.error_space``, and scores the fold's; with ``autospeed.oracle_smoothing``
    the errors are then averaged over that many steps either side within each episode
    (:func:`~autospeed_rl.objectives.episode_moving_average`), a candidate with no valid step
    (its error a placeholder) left out of its neighbours' means. The global torch seed, set
    before, decides them; train.py keeps them in the checkpoint, and a resumed run reads them
    from there.

    Raises:
        ValueError: fewer episodes than folds (a fold would be empty).
    """
    folds = cfg.autospeed.oracle_folds
    episode = rows["episode"].reshape(-1)
    if episode.unique().numel() < folds:
        raise ValueError(
            f"autospeed.oracle_folds={folds} needs at least as many episodes, got "
            f"{episode.unique().numel()}."
        )
    loc, scale = observation_stats(rows["observation"])
    settings = {"ratios": spec.ratios, "delta_dims": spec.delta_dims}
    settings["error_space"] = cfg.autospeed.error_space
    state_rows = rows.exclude(PIXELS_KEY)  # the oracle reads the state: no frame is copied
    errors = torch.empty(len(rows), len(spec.ratios))
    has_valid_step = torch.ones(len(rows), len(spec.ratios), dtype=torch.bool)
    for fold in range(folds):
        held = episode % folds == fold
        oracle = CandidateOracle(
            loc, scale, len(meta["tasks"]), len(spec.ratios), spec.horizon, spec.action_dim,
            cfg.model.trunk_cells,
        )  # fmt: skip
        others = make_training_buffer(state_rows[~held], spec, cfg.train.batch_size)
        fit_oracle(oracle, others.sample, steps=cfg.train.steps, lr=cfg.train.lr, **settings)
        scored = make_training_buffer(state_rows[held], spec, int(held.sum()))[:]
        with torch.no_grad():
            errors[held] = oracle_candidate_errors(oracle, scored, **settings)
        pad = scored.get(CANDIDATES_IS_PAD_KEY, None)
        if pad is not None:  # a candidate with no valid step holds a placeholder error
            has_valid_step[held] = ~pad.all(-1)
    return episode_moving_average(
        errors, episode, cfg.autospeed.oracle_smoothing, weights=has_valid_step
    )


def candidate_bounds(cfg: DictConfig, method: str) -> str:
    """What a candidate outside the action bounds is for ``method``: AutoSpeed's
    ``autospeed.out_of_bounds``; a one-ratio method's single target is the demonstration
    retimed as it is (``"infeasible"`` marks nothing there: the one candidate is kept)."""
    return cfg.autospeed.out_of_bounds if method == "autospeed" else "infeasible"


def make_training_buffer(
    rows: TensorDict,
    spec: SpeedSpec,
    batch_size: int,
    *,
    cameras: Sequence[str] = (),
    rank: int = 0,
    world_size: int = 1,
    out_of_bounds: str = "infeasible",
) -> TensorDictReplayBuffer:
    """Demonstration steps with their future windows; sampling yields the M candidates.

    ``out_of_bounds`` is :class:`~autospeed_rl.transforms.SpeedCandidates`' (what a
    candidate outside the action bounds is): see :func:`candidate_bounds`.

    The windows are gathered once over the whole flat dataset: ``ActionChunkTransform``
    cuts them at the episode ends that ``("next", "done")`` marks, so no window crosses
    into the next episode. The frames of ``cameras`` are kept as the rows hold them
    (memory-mapped by :func:`~autospeed_rl.data.load_demonstrations`): a batch reads its
    own. Under data parallelism each of the ``world_size`` ranks samples its share of
    every ``batch_size`` batch (:class:`~autospeed_rl.distributed.ShardSampler`).
    """
    if batch_size % world_size:
        raise ValueError(
            f"train.batch_size={batch_size} must divide into {world_size} equal shares (one "
            "per rank)."
        )
    candidates = SpeedCandidates.from_spec(spec, out_of_bounds=out_of_bounds)
    # "stage" is only known for scripted demonstrations; it is kept for diagnostics.
    kept = [key for key in ("observation", "task", "stage") if key in rows.keys()]
    flat = rows.select(*kept, "action", ("next", "done")).unsqueeze(0)
    windowed = ActionChunkTransform(candidates.window_length)(flat).squeeze(0)
    data = windowed.select(*kept, ("vla_action", "chunk"), "action_is_pad").contiguous()
    for name in cameras:  # after the copies above: the frames stay on disk
        data.set((PIXELS_KEY, name), rows.get((PIXELS_KEY, name)))
    return TensorDictReplayBuffer(
        storage=TensorStorage(data),
        sampler=ShardSampler(rank, world_size),
        batch_size=batch_size // world_size,
        transform=candidates,
    )


def make_optimizer(cfg: DictConfig, loss_fn: AutoSpeedLoss) -> torch.optim.Optimizer:
    """AdamW over the loss's parameters (the policy's and the ratio head's) at ``train.lr``."""
    return torch.optim.AdamW(loss_fn.parameters(), lr=cfg.train.lr, weight_decay=1e-4)


def make_schedule(cfg: DictConfig, policy: torch.nn.Module, spec: SpeedSpec) -> AutoSpeedSchedule:
    """The three-stage schedule over ``train.steps``: ``autospeed.average`` and ``follow``
    for a generative head with several ratios, ``"select"`` throughout otherwise."""
    generative = policy.is_generative and len(spec.ratios) > 1
    return AutoSpeedSchedule(
        cfg.train.steps,
        average=cfg.autospeed.average if generative else 0.0,
        follow=cfg.autospeed.follow if generative else 0.0,
    )


def env_class(cfg: DictConfig) -> type[EnvBase]:
    """The simulator class of ``env.name``: it knows its ``fps``, ``stage`` and ``hand``."""
    if cfg.env.name == "none":
        raise ValueError(
            "env.name is 'none' (demonstrations of a real robot): there is no simulator to "
            "evaluate in; evaluate on the robot, or set env.name to a simulator."
        )
    if cfg.env.name == "metaworld":
        from autospeed_rl.envs.metaworld import MetaWorldEnv

        return MetaWorldEnv
    if cfg.env.name == "aloha":
        from autospeed_rl.envs.aloha import AlohaEnv

        return AlohaEnv
    if cfg.env.name == "libero":
        from autospeed_rl.envs.libero import LiberoEnv

        return LiberoEnv
    raise ValueError(f"env.name must be one of {ENVS}, got {cfg.env.name!r}.")


def make_eval_env(
    cfg: DictConfig, meta: dict, task_id: int, *, cameras: bool = True
) -> tuple[EnvBase, dict]:
    """The simulator of ``env.name`` for task ``task_id`` of ``meta``, and its probes
    (:func:`episode_probes`).

    The env must run at the data's rate and observe what the data recorded: a policy trained
    on 2x-oversampled demonstrations, say, would otherwise move at half speed, so a mismatch
    is an error rather than a quietly wrong evaluation. ``cameras=False`` renders none of the
    policy's cameras (:func:`camera_options`), for a player that reads only the state (the
    scripted expert): a frame costs more than a simulator step.
    """
    cls, task = env_class(cfg), meta["tasks"][task_id]
    options = {"high_gain": cfg.env.high_gain} if cfg.env.name == "aloha" else {}
    if cameras:
        options.update(camera_options(cfg, meta))
    env = cls(task, task_id=task_id, max_steps=cfg.eval.max_steps, **options)
    obs_dim = env.observation_spec["observation"].shape[-1]
    if obs_dim != meta["obs_dim"] or cls.fps != meta["fps"]:
        raise ValueError(
            f"the {cfg.env.name} env for {task!r} observes {obs_dim} dims at {cls.fps} Hz but "
            f"the demonstrations recorded {meta['obs_dim']} dims at {meta['fps']} Hz "
            f"(oversample={meta.get('oversample', 1)})."
        )
    return env, episode_probes(cls, task)


def camera_options(cfg: DictConfig, meta: dict) -> dict:
    """The simulator's keyword arguments that render the policy's cameras as the dataset's
    frames were rendered: their size and meta.json's ``render_quality`` (none without
    cameras)."""
    cameras = policy_cameras(cfg, meta)
    if not cameras:
        return {}
    sizes = {tuple(size) for size in cameras.values()}
    if len(sizes) != 1:
        raise ValueError(
            f"the policy sees the cameras {cameras} at different sizes; the simulator renders "
            "its cameras at one size."
        )
    if "render_quality" not in meta:
        raise ValueError(
            f"the policy sees the cameras {list(cameras)}, and meta.json has no render_quality "
            "to render them as they were recorded (a scripted collection records it)."
        )
    return render_options(list(cameras), sizes.pop(), meta["render_quality"])


def episode_probes(cls: type[EnvBase], task: str) -> dict:
    """The keyword arguments of :func:`~autospeed_rl.eval.evaluate` that trace an episode of
    ``task``: ``stage_fn`` (a rollout to the stage of each step, 0 free motion and 1 near
    contact) and ``hand_fn`` (a tensordict of observations to the hand positions), from the
    env class's ``stage`` and ``hand``; and ``tracking_fn`` (the servos' lag in a step's
    result) when the class has ``tracking`` (a position-controlled arm: ALOHA)."""

    def stage_fn(rollout):
        return cls.stage(task, rollout["observation"]).tolist()

    def hand_fn(td):
        return cls.hand(td["observation"])

    def tracking_fn(td):
        return cls.tracking(td["tracking_error"])

    probes = {"stage_fn": stage_fn, "hand_fn": hand_fn}
    if hasattr(cls, "tracking"):
        probes["tracking_fn"] = tracking_fn
    return probes


def reward_levels(cfg: DictConfig) -> dict[str, tuple[str, ...]] | None:
    """What each value of the env's staged reward means, per task (ALOHA's
    :data:`~autospeed_rl.envs.aloha.REWARD_LEVELS`), for a report's failures by reward;
    None for a dense reward."""
    return getattr(env_class(cfg), "reward_levels", None)


def make_execution(cfg: DictConfig, method: str, spec: SpeedSpec) -> Transform:
    """How a trained policy's chunks become actions: ACT's temporal ensembling for vanilla
    and the constant speed-up (its chunks are already retimed: one chunk step per control
    step executes them at their ratio), NTA for AutoSpeed (or for the others with
    ``execution.window``).

    ``execution.window`` (None: every chunk that covers the step) bounds how many control
    steps of chunks are aggregated; 1 executes the newest chunk's first step alone (for
    vanilla, the first action of each chunk; for AutoSpeed, its first ``r``-step increment).
    ``execution.max_speed_change`` is NTA's bound on the executed speed's change per step.
    """
    window = cfg.execution.window
    one_ratio = method != "autospeed"
    if one_ratio and window is None:
        return TemporalEnsemble(spec.horizon, decay=cfg.execution.decay, delta_dims=spec.delta_dims)
    # NTA reads no ratio for a one-ratio method: its chunks' steps are executed one by one
    return NonlinearTemporalAggregation.from_spec(
        spec.with_ratios([1.0]) if one_ratio else spec,
        decay=cfg.execution.decay,
        window=window,
        ratio_key=None if one_ratio else RATIO_KEY,
        max_speed_change=cfg.execution.max_speed_change,
    )
