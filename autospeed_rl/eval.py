"""Evaluation: success rate and episode length with intervals, per-episode ratio traces.

The paper's metrics: SR, the fraction of episodes that succeed, and Len, the mean number of
steps to success over the successful episodes (so episodes must end at success for Len to
mean anything). Methods are evaluated on the same episode seeds, which makes paired
comparisons possible (:func:`compare`). :func:`evaluate` runs a policy in an env;
:func:`evaluate_checkpoint` and :func:`evaluate_expert` run a trained run or the scripted
expert on a recipe config's tasks and seeds.
"""

from __future__ import annotations

import atexit
import math
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from statistics import NormalDist

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from autospeed_rl import _progress
from autospeed_rl.checkpoint import load_checkpoint, read_checkpoint
from autospeed_rl.deploy import ChunkRunner, runner_policy
from autospeed_rl.keys import PROGRESS_KEY, RATIO_KEY
from autospeed_rl.launch import forkserver, main_script_hidden
from autospeed_rl.makers import make_eval_env, make_execution

__all__ = [
    "EpisodeResult",
    "bootstrap_interval",
    "compare",
    "episode_result",
    "eval_seeds",
    "evaluate",
    "evaluate_checkpoint",
    "evaluate_expert",
    "evaluate_runner",
    "play_episode",
    "playable",
    "run_episode",
    "summarize",
    "wilson_interval",
]


@dataclass
class EpisodeResult:
    """One evaluation episode.

    Attributes:
        seed: the episode seed (env and torch).
        success: whether the episode reached success.
        steps_to_success: the 1-based step at which success was first reached, or None.
        steps: how many steps the episode ran.
        ratio_trace: the executed speed of each step (the progress clock's increments
            under NonlinearTemporalAggregation; empty when the env has no progress clock).
        stage_trace: the task stage of each step, when a ``stage_fn`` was given.
        speed_trace: the hand's speed at each step (distance moved, in the env's length
            unit per control step), when a ``hand_fn`` was given.
        head_ratio_trace: the ratio the policy asked for at each step (its ratio head's
            output, ``ratio_key``), which NTA blends into ``ratio_trace``; on a step where a
            policy that numbers its chunks issued none, the ratio carried over from its last
            query. Empty when the policy writes none.
        tracking_trace: how far the servos lag their targets after each step (a
            ``tracking_fn`` of the step's result: :meth:`AlohaEnv.tracking
            <autospeed_rl.envs.aloha.AlohaEnv.tracking>`, radians), when one was given.
        reward_trace: the reward of each step (``("next", reward_key)``): with ALOHA's
            staged reward its maximum is how far a failed episode got.
    """

    seed: int
    success: bool
    steps_to_success: int | None
    steps: int
    ratio_trace: list[float] = field(default_factory=list)
    stage_trace: list[int] = field(default_factory=list)
    speed_trace: list[float] = field(default_factory=list)
    head_ratio_trace: list[float] = field(default_factory=list)
    tracking_trace: list[float] = field(default_factory=list)
    reward_trace: list[float] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def play_episode(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    seed: int,
    *,
    max_steps: int,
) -> TensorDictBase:
    """The rollout ``[T]`` of one episode of ``policy`` in ``env`` (unbatched) from ``seed``.

    ``env.set_seed(seed)`` and ``torch.manual_seed(seed)`` come first, so that the initial
    state and any sampling in the policy are reproducible. The episode runs until done or
    ``max_steps``.
    """
    if env.batch_size:
        raise ValueError(
            f"an episode plays in an unbatched env, got batch_size={tuple(env.batch_size)}."
        )
    env.set_seed(int(seed))
    torch.manual_seed(int(seed))
    with torch.no_grad():
        return env.rollout(max_steps, policy, break_when_any_done=True)


def run_episode(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    seed: int,
    *,
    max_steps: int,
    **traces,
) -> EpisodeResult:
    """One episode of ``policy`` in ``env`` from ``seed`` (:func:`play_episode`), as its
    :func:`episode_result` with the ``traces`` options."""
    rollout = play_episode(env, policy, seed, max_steps=max_steps)
    return episode_result(rollout, seed, **traces)


def episode_result(
    rollout: TensorDictBase,
    seed: int,
    *,
    success_key: NestedKey = "success",
    reward_key: NestedKey | None = "reward",
    progress_key: NestedKey | None = PROGRESS_KEY,
    ratio_key: NestedKey | None = RATIO_KEY,
    stage_fn: Callable[[TensorDictBase], list[int]] | None = None,
    hand_fn: Callable[[TensorDictBase], torch.Tensor] | None = None,
    tracking_fn: Callable[[TensorDictBase], torch.Tensor] | None = None,
) -> EpisodeResult:
    """The :class:`EpisodeResult` of an episode's rollout ``[T]`` played from ``seed``.

    The episode succeeds if ``("next", success_key)`` is ever True. ``stage_fn`` maps the
    rollout ``[T]`` to the stage of each step; ``hand_fn`` maps a tensordict ``[T]`` of
    observations to the hand positions ``[T, 3]`` (or ``[T, k, 3]`` for ``k`` hands), and
    the speed of step ``t`` is the distance from its hand positions to those of
    ``("next", ...)`` (the mean over the hands); ``tracking_fn`` maps the tensordict ``[T]``
    of each step's result (``("next", ...)``) to the servos' lag ``[T]``. ``progress_key``
    and ``ratio_key`` name the executed and the requested ratio (NTA's clock, the ratio
    head's output), traced where the rollout holds them, as is the reward ``reward_key``.
    """
    success = rollout.get(("next", success_key), default=None)
    if success is None:
        raise KeyError(
            f"the env writes no ('next', {success_key!r}) entry: pass the key that marks success."
        )
    success = success.reshape(len(rollout), -1).any(-1)
    first = int(success.nonzero()[0, 0]) + 1 if success.any() else None
    trace = []
    if progress_key is not None and progress_key in rollout.keys(True):
        now = rollout.get(progress_key).reshape(len(rollout))
        after = rollout.get(("next", progress_key)).reshape(len(rollout))
        trace = (after - now).tolist()
    asked = []
    if ratio_key is not None and ratio_key in rollout.keys(True):
        asked = rollout.get(ratio_key).reshape(len(rollout)).tolist()
    stages = [] if stage_fn is None else [int(s) for s in stage_fn(rollout)]
    speeds = []
    if hand_fn is not None:
        moved = hand_fn(rollout.get("next")) - hand_fn(rollout)
        speeds = moved.norm(dim=-1).reshape(len(rollout), -1).mean(-1).tolist()
    lag = [] if tracking_fn is None else tracking_fn(rollout.get("next")).reshape(-1).tolist()
    rewards = []
    if reward_key is not None and ("next", reward_key) in rollout.keys(True):
        rewards = rollout.get(("next", reward_key)).reshape(len(rollout)).tolist()
    return EpisodeResult(
        seed=int(seed),
        success=first is not None,
        steps_to_success=first,
        steps=len(rollout),
        ratio_trace=trace,
        stage_trace=stages,
        speed_trace=speeds,
        head_ratio_trace=asked,
        tracking_trace=lag,
        reward_trace=rewards,
    )


def evaluate(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    seeds: Sequence[int],
    *,
    max_steps: int,
    success_key: NestedKey = "success",
    progress_key: NestedKey | None = PROGRESS_KEY,
    ratio_key: NestedKey | None = RATIO_KEY,
    stage_fn: Callable[[TensorDictBase], list[int]] | None = None,
    hand_fn: Callable[[TensorDictBase], torch.Tensor] | None = None,
    tracking_fn: Callable[[TensorDictBase], torch.Tensor] | None = None,
    reward_key: NestedKey | None = "reward",
    progress_bar: bool = True,
    description: str = "eval",
) -> list[EpisodeResult]:
    """Runs one episode per seed (see :func:`run_episode`), with a progress bar."""
    results = []
    bar = _progress.progress_bar(seeds, desc=description, enabled=progress_bar, leave=False)
    for seed in bar:
        results.append(
            run_episode(
                env,
                policy,
                seed,
                max_steps=max_steps,
                success_key=success_key,
                progress_key=progress_key,
                ratio_key=ratio_key,
                stage_fn=stage_fn,
                hand_fn=hand_fn,
                tracking_fn=tracking_fn,
                reward_key=reward_key,
            )
        )
        bar.set_postfix(sr=f"{np.mean([r.success for r in results]):.2f}", refresh=False)
    return results


def wilson_interval(successes: int, trials: int, *, level: float = 0.95) -> tuple[float, float]:
    r"""The Wilson score interval for a binomial proportion.

    .. math::

        \frac{\hat p + z^2 / 2n \pm z \sqrt{\hat p (1 - \hat p) / n + z^2 / 4n^2}}{1 + z^2 / n}

    Examples:
        >>> [round(x, 4) for x in wilson_interval(8, 10)]
        [0.4902, 0.9433]
    """
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(
            f"need 0 <= successes <= trials and trials >= 1, got {successes}/{trials}."
        )
    z = NormalDist().inv_cdf(0.5 + level / 2)
    p = successes / trials
    centre = p + z * z / (2 * trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials))
    scale = 1 + z * z / trials
    return max(0.0, (centre - half) / scale), min(1.0, (centre + half) / scale)


def bootstrap_interval(
    values: Sequence[float] | np.ndarray,
    *,
    statistic: Callable[[np.ndarray], float] = np.mean,
    level: float = 0.95,
    resamples: int = 10_000,
    seed: int = 0,
) -> tuple[float, float]:
    """The percentile bootstrap interval of ``statistic`` over ``values`` (rows resampled).

    ``values`` may be ``[n]`` or ``[n, k]`` (paired samples: rows are resampled whole and
    ``statistic`` receives ``[n, k]``). NaN when there are no values.
    """
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, len(values), size=(resamples, len(values)))
    stats = np.array([statistic(values[r]) for r in rows])
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(stats, [tail, 100 - tail])
    return float(low), float(high)


def summarize(results: Sequence[EpisodeResult], *, level: float = 0.95, seed: int = 0) -> dict:
    """SR with its Wilson interval and Len with its bootstrap interval.

    Returns:
        ``{"episodes", "successes", "sr", "sr_ci", "len", "len_ci"}``; ``len`` and
        ``len_ci`` are NaN when no episode succeeded.
    """
    if not results:
        raise ValueError("summarize needs at least one episode.")
    successes = [r for r in results if r.success]
    lengths = [r.steps_to_success for r in successes]
    return {
        "episodes": len(results),
        "successes": len(successes),
        "sr": len(successes) / len(results),
        "sr_ci": list(wilson_interval(len(successes), len(results), level=level)),
        "len": float(np.mean(lengths)) if lengths else math.nan,
        "len_ci": list(bootstrap_interval(lengths, level=level, seed=seed)),
    }


def compare(
    baseline: Sequence[EpisodeResult],
    method: Sequence[EpisodeResult],
    *,
    level: float = 0.95,
    seed: int = 0,
) -> dict:
    """Pairs two evaluations episode by episode (they must share their seeds).

    Returns:
        ``episodes``; the 2x2 counts ``both``, ``only_baseline``, ``only_method``,
        ``neither``; ``sr_diff`` (method - baseline) with a paired bootstrap interval;
        over the seeds where both succeeded, ``len_baseline``, ``len_method`` and
        ``len_ratio`` (method / baseline, ratio of means) with a paired bootstrap interval.
    """
    for name, results in (("baseline", baseline), ("method", method)):
        seeds = [r.seed for r in results]
        if len(set(seeds)) != len(seeds):
            repeated = sorted({s for s in seeds if seeds.count(s) > 1})
            raise ValueError(f"the {name} evaluation repeats the seeds {repeated}: pair by seed.")
    by_seed = {r.seed: r for r in baseline}
    other = {r.seed: r for r in method}
    if by_seed.keys() != other.keys():
        missing = sorted(by_seed.keys() ^ other.keys())
        raise ValueError(f"the two evaluations must share their seeds; unmatched: {missing}.")
    seeds = sorted(by_seed)
    pairs = np.array([[by_seed[s].success, other[s].success] for s in seeds], dtype=np.float64)
    both = [s for s in seeds if by_seed[s].success and other[s].success]
    lengths = np.array(
        [[by_seed[s].steps_to_success, other[s].steps_to_success] for s in both], dtype=np.float64
    ).reshape(-1, 2)

    def ratio_of_means(rows: np.ndarray) -> float:
        return float(rows[:, 1].mean() / rows[:, 0].mean())

    return {
        "episodes": len(seeds),
        "both": len(both),
        "only_baseline": int(((pairs[:, 0] == 1) & (pairs[:, 1] == 0)).sum()),
        "only_method": int(((pairs[:, 0] == 0) & (pairs[:, 1] == 1)).sum()),
        "neither": int(((pairs[:, 0] == 0) & (pairs[:, 1] == 0)).sum()),
        "sr_diff": float(pairs[:, 1].mean() - pairs[:, 0].mean()),
        "sr_diff_ci": list(
            bootstrap_interval(
                pairs,
                statistic=lambda rows: rows[:, 1].mean() - rows[:, 0].mean(),
                level=level,
                seed=seed,
            )
        ),
        "len_baseline": float(lengths[:, 0].mean()) if len(both) else math.nan,
        "len_method": float(lengths[:, 1].mean()) if len(both) else math.nan,
        "len_ratio": ratio_of_means(lengths) if len(both) else math.nan,
        "len_ratio_ci": list(
            bootstrap_interval(lengths, statistic=ratio_of_means, level=level, seed=seed)
        ),
    }


def eval_seeds(cfg: DictConfig, task_id: int) -> list[int]:
    """Task ``task_id``'s episode seeds: ``eval.seed + 1000 task_id + i``, ``i < eval.episodes``.

    The same for every method, and distinct across tasks, so that episodes pair up by seed.
    """
    return [cfg.eval.seed + 1000 * task_id + i for i in range(cfg.eval.episodes)]


def evaluate_checkpoint(
    cfg: DictConfig, checkpoint: str | Path, *, progress: bool = True
) -> dict[str, list[EpisodeResult]]:
    """``{task: episodes}`` of a trained run, through TE (vanilla) or NTA.

    The policy, its ratio head and the speed spec are the checkpoint's
    (:func:`~autospeed_rl.checkpoint.load_checkpoint`); ``cfg`` gives the evaluation
    (``eval.*``, ``env.*``) and the execution (``execution.*``: see
    :func:`~autospeed_rl.makers.make_execution`; ``execution.ratio_rule`` and
    ``ratio_quantile`` say how the ratio head's output is read, see
    :func:`~autospeed_rl.modules.ratio_from_logits`). ``model.horizon`` must be the
    checkpoint's: the aggregation runs the chunks the policy was trained to predict. A
    checkpoint short of its run's ``train.steps`` (a run stopped or still going) is refused
    unless ``eval.allow_incomplete``. Each task runs the seeds of :func:`eval_seeds` in
    :func:`~autospeed_rl.makers.make_eval_env`'s env.
    """
    # the checks read the file's state; the policy is built once, where it plays
    state = playable(cfg, checkpoint)
    player = ("checkpoint", str(checkpoint))
    return _evaluate_tasks(cfg, state["meta"], player, state["method"], progress=progress)


def playable(cfg: DictConfig, checkpoint: str | Path) -> dict:
    """The checkpoint's state (:func:`~autospeed_rl.checkpoint.read_checkpoint`), checked to
    be complete (or ``eval.allow_incomplete``) and of ``cfg``'s ``model.horizon``: what an
    evaluation refuses before it builds anything."""
    state = read_checkpoint(checkpoint)
    step, steps = state["step"], state["config"]["train"]["steps"]
    if step < steps:
        if not cfg.eval.allow_incomplete:
            raise ValueError(
                f"{checkpoint} is at step {step} of its run's {steps}: finish the run with "
                "train.py, or set eval.allow_incomplete=true to evaluate it as it is."
            )
        warnings.warn(f"{checkpoint}: evaluating step {step} of {steps}.", stacklevel=3)
    horizon = state["spec"]["horizon"]
    if cfg.model.horizon != horizon:
        raise ValueError(
            f"model.horizon={cfg.model.horizon} but {checkpoint} was trained with "
            f"model.horizon={horizon}: evaluate it with its own."
        )
    return state


def evaluate_runner(
    cfg: DictConfig,
    checkpoint: str | Path,
    *,
    latency: float,
    asynchronous: bool,
    progress: bool = True,
) -> dict[str, list[EpisodeResult]]:
    """``{task: episodes}`` of a trained run driven by a
    :class:`~autospeed_rl.deploy.ChunkRunner`, whose chunks take ``latency`` control periods
    to predict while the simulator goes on (the robot's case); the same seeds, envs and
    execution rule as :func:`evaluate_checkpoint`, which is the runner at ``latency=0``, and
    the same checks of the checkpoint. Serial (``eval.workers`` is not read)."""
    state = playable(cfg, checkpoint)
    runner = ChunkRunner.from_checkpoint(
        checkpoint, latency=latency, asynchronous=asynchronous, execution=cfg.execution
    )
    meta, mode = state["meta"], "async" if asynchronous else "sync"
    episodes = {}
    for task_id, task in enumerate(meta["tasks"]):
        env, probes = make_eval_env(cfg, meta, task_id)
        env = TransformedEnv(env, InitTracker())
        episodes[task] = evaluate(
            env, runner_policy(runner), eval_seeds(cfg, task_id),
            max_steps=cfg.eval.max_steps, progress_bar=progress,
            description=f"eval {state['method']} {task} latency {latency:g} {mode}", **probes,
        )  # fmt: skip
    return episodes


def evaluate_expert(
    cfg: DictConfig, meta: dict, *, progress: bool = True
) -> dict[str, list[EpisodeResult]] | None:
    """The scripted expert at full speed on the evaluation seeds: the limit of the speed-up.

    Meta-World's :class:`~autospeed_rl.data.metaworld_demos.ScriptedExpert`, ALOHA's
    :class:`~autospeed_rl.data.aloha_demos.AlohaExpertPolicy` (ACT's schedule, under the
    controller of ``env.high_gain``, grasping as the collection of ``meta`` did) and LIBERO's
    :class:`~autospeed_rl.data.libero_experts.LiberoExpert`; None without a simulator, or on
    LIBERO where a task of ``meta`` has no expert.
    """
    if cfg.env.name not in ("metaworld", "aloha", "libero"):
        return None
    if cfg.env.name == "libero":
        from autospeed_rl.data.libero_experts import LIBERO_EXPERT_TASKS

        if not set(meta["tasks"]) <= set(LIBERO_EXPERT_TASKS):
            return None
    return _evaluate_tasks(cfg, meta, ("expert",), "expert", progress=progress)


#: What plays the episodes: ``("checkpoint", path)`` or ``("expert",)``. A description, not
#: a policy, so that every worker of a parallel evaluation builds its own from it.
Player = tuple[str, ...]


def _sees_cameras(player: Player) -> bool:
    """Whether the player reads the policy's cameras (the scripted experts read the state)."""
    return player[0] == "checkpoint"


def _evaluate_tasks(
    cfg: DictConfig, meta: dict, player: Player, label: str, *, progress: bool
) -> dict[str, list[EpisodeResult]]:
    """``{task: episodes}`` of ``player`` on :func:`eval_seeds`, in ``eval.workers`` workers.

    With several workers, each task's seeds are dealt out in ``eval.workers`` blocks, and a
    block runs in a worker exactly as the serial loop runs it (its own env, policy and
    execution transform, each episode from its own seed), with one torch thread; the
    episodes come back in the serial order. The workers are processes forked from
    :func:`~autospeed_rl.launch.forkserver`'s server (``eval.engine=processes``) or Ray
    tasks (``eval.engine=ray``).
    """
    tasks, workers = meta["tasks"], cfg.eval.workers
    if workers == 1:
        policy_for, execution = _make_player(cfg, meta, player)
        return {
            task: _play(cfg, meta, policy_for, execution, task_id, eval_seeds(cfg, task_id),
                        cameras=_sees_cameras(player), progress_bar=progress,
                        description=f"eval {label} {task}")
            for task_id, task in enumerate(tasks)
        }  # fmt: skip

    config = OmegaConf.to_container(cfg, resolve=True)
    jobs = [
        (config, meta, player, task_id, seeds[i::workers])
        for task_id in range(len(tasks))
        for seeds in [eval_seeds(cfg, task_id)]
        for i in range(min(workers, len(seeds)))
    ]
    run = _ray_jobs if cfg.eval.engine == "ray" else _process_jobs
    episodes: dict[tuple[int, int], EpisodeResult] = {}  # by (task id, seed)
    bar = _progress.progress_bar(
        total=sum(len(job[-1]) for job in jobs), desc=f"eval {label} x{workers}",
        enabled=progress, leave=False,
    )  # fmt: skip
    with bar:
        for task_id, block in run(cfg, jobs):
            episodes.update(((task_id, r.seed), r) for r in block)
            bar.update(len(block))
    return {
        task: [episodes[task_id, seed] for seed in eval_seeds(cfg, task_id)]
        for task_id, task in enumerate(tasks)
    }


def _process_jobs(cfg: DictConfig, jobs: list[tuple]) -> Iterator[tuple[int, list]]:
    """``(task id, episodes)`` of each job, run in ``eval.workers`` processes, as they
    finish."""
    pool = _process_pool(cfg.eval.workers)
    try:
        with main_script_hidden():  # the workers start as the jobs are submitted
            futures = {pool.submit(_play_block, *job): job[3] for job in jobs}
        for future in as_completed(futures):
            yield futures[future], future.result()
    except BaseException:  # a failed job, or the caller gone: nothing more runs, no pool kept
        _close_process_pool()
        raise


_POOL: dict[int, ProcessPoolExecutor] = {}  # the one kept pool, by its number of workers


def _process_pool(workers: int) -> ProcessPoolExecutor:
    """The pool of ``workers`` processes, kept for the next evaluation (``compare.py`` runs
    several): a worker's start (importing torch and this library) costs seconds."""
    if workers not in _POOL:
        _close_process_pool()
        # forked from a server that never ran MuJoCo/GL or a torch thread, its imports done
        _POOL[workers] = ProcessPoolExecutor(workers, mp_context=forkserver())
    return _POOL[workers]


@atexit.register
def _close_process_pool() -> None:
    for pool in _POOL.values():
        pool.shutdown(wait=False, cancel_futures=True)
    _POOL.clear()


def _ray_jobs(cfg: DictConfig, jobs: list[tuple]) -> Iterator[tuple[int, list]]:
    """``(task id, episodes)`` of each job, run as a Ray task (one CPU each), as they finish.

    ``eval.ray_address`` null starts a local Ray with ``eval.workers`` CPUs (once per
    process); an address (``auto``, ``ray://host:10001``) joins that cluster, whose nodes
    need this package installed and the checkpoint's path readable.
    """
    try:
        import ray
    except ImportError:
        raise ImportError(
            "eval.engine=ray needs Ray: pip install -c constraints.txt -e '.[cluster]'."
        ) from None
    if not ray.is_initialized():
        address = cfg.eval.ray_address
        cpus = cfg.eval.workers if address is None else None
        ray.init(address=address, num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    play = ray.remote(num_cpus=1)(_play_block)
    pending = {play.remote(*job): job[3] for job in jobs}
    while pending:
        (done,), _ = ray.wait(list(pending), num_returns=1)
        yield pending.pop(done), ray.get(done)


def _make_player(
    cfg: DictConfig, meta: dict, player: Player
) -> tuple[Callable[[str], Callable], Callable[[], object] | None]:
    """``policy_for(task, env)`` and the ``execution()`` transform factory (None: none) of a
    player; ALOHA's expert grasps as the dataset of ``meta`` was collected, LIBERO's reads
    its env's simulator."""
    if player[0] == "expert" and cfg.env.name == "aloha":
        from autospeed_rl.data.aloha_demos import AlohaDemoSettings, AlohaExpertPolicy

        lift = AlohaDemoSettings.grasp_lift_of(meta)
        # it plans each episode at its first step
        return (lambda task, env: AlohaExpertPolicy(task, grasp_lift=lift)), InitTracker
    if player[0] == "expert" and cfg.env.name == "libero":
        from autospeed_rl.data.libero_experts import LiberoExpert

        return (lambda task, env: LiberoExpert(env)), None
    if player[0] == "expert":
        from autospeed_rl.data.metaworld_demos import ScriptedExpert

        return (lambda task, env: ScriptedExpert(task)), None
    run = load_checkpoint(player[1])
    actor = run.actor(cfg.execution)
    return (lambda task, env: actor), (lambda: make_execution(cfg, run.method, run.spec))


def _play(
    cfg: DictConfig,
    meta: dict,
    policy_for: Callable[[str, EnvBase], Callable],
    execution: Callable[[], object] | None,
    task_id: int,
    seeds: Sequence[int],
    *,
    cameras: bool,
    **options,
) -> list[EpisodeResult]:
    """Task ``task_id``'s episodes on ``seeds`` in a fresh env (and execution transform);
    ``cameras=False`` (the scripted expert: it reads the state) renders none."""
    env, probes = make_eval_env(cfg, meta, task_id, cameras=cameras)
    policy = policy_for(meta["tasks"][task_id], env)
    if execution is not None:
        env = TransformedEnv(env, execution())
    return evaluate(env, policy, seeds, max_steps=cfg.eval.max_steps, **probes, **options)


def _play_block(
    config: dict, meta: dict, player: Player, task_id: int, seeds: list[int]
) -> list[EpisodeResult]:
    """A worker's block of episodes (the config travels as a plain container), on one torch
    thread: the workers share the machine's cores."""
    torch.set_num_threads(1)
    cfg = OmegaConf.create(config)
    policy_for, execution = _make_player(cfg, meta, player)
    return _play(cfg, meta, policy_for, execution, task_id, seeds,
                 cameras=_sees_cameras(player), progress_bar=False)  # fmt: skip
