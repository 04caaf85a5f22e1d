"""Recipe configs: a typed schema, an omegaconf YAML file, dotted ``key=value`` overrides.

The YAML files under ``recipes/configs`` are the user's interface; :class:`RecipeConfig` is
their schema and the one place that holds the defaults. :func:`make_config` merges a file and
its overrides onto the schema, so that an unknown key (``train.stpes=10``), a value of the
wrong type (``train.steps=ten``) or a missing required key fails when the config is loaded,
naming the key; :func:`check_config` then refuses values outside their choices and
impossible combinations.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from autospeed_rl.acceleration import PRECISIONS
from autospeed_rl.data.aloha_demos import AlohaDemoSettings
from autospeed_rl.data.metaworld_demos import DemoSettings
from autospeed_rl.distributed import DEVICE_CHOICES
from autospeed_rl.envs.cameras import RENDER_QUALITIES
from autospeed_rl.errors import ERROR_SPACES
from autospeed_rl.modules.factory import HEADS
from autospeed_rl.modules.image_encoders import check_backbone_options
from autospeed_rl.modules.ratio_head import RATIO_RULES
from autospeed_rl.retiming import check_ratios
from autospeed_rl.spec import DEFAULT_HORIZON, DEFAULT_RATIOS, check_cost_denominator
from autospeed_rl.transforms.speed_candidates import OUT_OF_BOUNDS

__all__ = [
    "DATA_SOURCES",
    "ENVS",
    "METHODS",
    "POLICY_HEADS",
    "RecipeConfig",
    "RESUME_MAY_CHANGE",
    "check_config",
    "check_frontier_sweeps",
    "config_of",
    "resume_changes",
    "load_config",
    "make_config",
]

#: What ``compare.py`` can train and evaluate: vanilla behaviour cloning (the baseline of
#: every comparison), AutoSpeed, the constant speed-up (``constant.ratio`` everywhere) and
#: DemoSpeedup (``recipes/demospeedup.py``: demonstrations downsampled by a proxy's entropy).
METHODS = ("vanilla", "autospeed", "constant", "demospeedup")
#: whose candidate errors the selection reads (``autospeed.scorer``)
SCORERS = ("policy", "oracle")
DATA_SOURCES = ("metaworld", "aloha", "libero", "imported")
ENVS = ("metaworld", "aloha", "libero", "none")
#: ``model.head``: a :func:`~autospeed_rl.modules.make_chunk_policy` head, or ACT.
POLICY_HEADS = (*HEADS, "act")


@dataclass
class EnvConfig:
    """The simulator that evaluates (``name``: ``metaworld``, ``aloha``, ``libero`` or ``none``)."""

    name: str = MISSING
    tasks: list[str] = field(default_factory=list)  # what the scripted experts collect
    high_gain: bool = False  # ALOHA: the stiffer position controller (``AlohaEnv``)


@dataclass
class HumanPaceConfig:
    """Meta-World's ``pace_model: human`` operator (LIBERO's too): the fields of the same names of
    :class:`~autospeed_rl.data.DemoSettings`, which owns their defaults (the reasoning is in
    :mod:`autospeed_rl.data.metaworld_demos`)."""

    cruise_range: list[float] = field(default_factory=lambda: list(DemoSettings.cruise_range))
    jitter_range: list[float] = field(default_factory=lambda: list(DemoSettings.jitter_range))
    pause_rate: float = DemoSettings.pause_rate
    correction_rate: float = DemoSettings.correction_rate
    correction: float = DemoSettings.correction
    gripper_rate: float = DemoSettings.gripper_rate


@dataclass
class DataConfig:
    """Where the demonstrations come from and, for the scripted experts, how they are paced."""

    source: str = MISSING  # metaworld | aloha | libero (scripted) | imported (data.dir as is)
    dir: str = MISSING
    num_demos: int = 50  # per task
    pace_model: str = "human"  # see DemoSettings / AlohaDemoSettings
    pace_min: float = 0.15
    human: HumanPaceConfig = field(default_factory=HumanPaceConfig)  # Meta-World, LIBERO
    max_steps: int = 500
    oversample: int = 1
    # the simulator's cameras whose frames are recorded, at image_size (height, width)
    cameras: list[str] = field(default_factory=list)
    # null: the simulator's (Meta-World 84 x 84, ALOHA 480 x 640)
    image_size: list[int] | None = None
    render_quality: str = "full"  # full | fast (no shadows, reflections, multisampling)
    contact_pace_max: float = 0.6  # ALOHA only
    free_pace_min: float = 0.7  # ALOHA only
    # ALOHA only: how far above ACT's the grasps close, in m (AlohaDemoSettings.grasp_lift)
    grasp_lift: float = 0.0


@dataclass
class ACTConfig:
    """The sizes of :class:`~autospeed_rl.modules.ACTChunkPolicy` (``model.head: act``)."""

    hidden_dim: int = 128
    nheads: int = 4
    num_encoder_layers: int = 2
    num_decoder_layers: int = 3
    latent_dim: int = 32
    dropout: float = 0.1
    kl_weight: float = 10.0


@dataclass
class ImageConfig:
    """The camera encoder (:class:`~autospeed_rl.modules.CameraEncoder`) of a policy that
    sees the dataset's cameras."""

    # the recorded cameras the policy sees ([]: none, a state-only policy)
    cameras: list[str] = field(default_factory=list)
    encoder: str = "conv"  # conv (a small convnet) | resnet18
    # features per camera (null: the encoder's own, conv 64; resnet18 gives 512 only)
    features: int | None = None
    # resnet18's batch norms: train (torchvision's) | frozen (the loaded statistics, as ACT)
    batch_norm: str = "train"
    # a state_dict file of the encoder to start from (torch.load(weights_only=True), e.g.
    # torchvision's resnet18 weights saved where torchvision runs); null: random init
    weights: str | None = None
    # what the images are normalised by: the dataset's frames (per channel) | imagenet (the
    # statistics pretrained ImageNet weights expect)
    normalize: str = "dataset"
    shift: int = 0  # random-shift augmentation while training, in pixels (DrQ, BAKU: 4)


@dataclass
class ModelConfig:
    """The chunk policy (``head``: ``mlp`` | ``diffusion`` | ``flow`` | ``act``)."""

    head: str = "mlp"
    horizon: int = DEFAULT_HORIZON
    num_steps: int = 10  # sampling steps of a generative head
    hidden: int = 256
    feature_dim: int = 256
    trunk_cells: list[int] = field(default_factory=lambda: [256])
    # half-open [start, stop) ranges of the state dims the policy reads (null: all)
    observation_ranges: list[list[int]] | None = None
    image: ImageConfig = field(default_factory=ImageConfig)
    act: ACTConfig = field(default_factory=ACTConfig)


@dataclass
class AutoSpeedConfig:
    """The method's settings (see :class:`~autospeed_rl.objectives.AutoSpeedLoss`)."""

    ratios: list[float] = field(default_factory=lambda: list(DEFAULT_RATIOS))
    w: float = 0.0
    ratio_coef: float = 1.0
    ratio_detach: bool = False
    # the ratio head's hidden layer sizes ([]: a linear classifier over the features)
    ratio_cells: list[int] = field(default_factory=lambda: [128])
    error_space: str = "action"
    # a candidate outside the action bounds: infeasible (never selected) | allow (selected
    # like any other, for an env that clips its actions; SpeedCandidates)
    out_of_bounds: str = "infeasible"
    average: float = 0.2  # the three-stage schedule's fractions, generative heads only
    follow: float = 0.2
    # score a row's candidates again only once its stored errors are this many steps old
    # (objectives.ScoreCache); null: every sampled row every step, the paper's
    rescore_every: int | None = None
    # whose errors the selection reads: policy (the policy's own, the paper's) | oracle (a
    # model that fits every candidate, cross-fitted over oracle_folds folds of the
    # demonstrations, objectives.CandidateOracle, makers.oracle_errors): the policy fits best
    # what it selected, and its errors then keep the selection where it began
    scorer: str = "policy"
    oracle_folds: int = 5
    # the oracle's errors averaged over this many steps either side within each episode
    # (objectives.episode_moving_average): selections that change with the stage, not the noise
    oracle_smoothing: int = 0


@dataclass
class ConstantConfig:
    """The "just play it faster" baseline: trained on the demonstrations retimed at ``ratio``
    and executed at it everywhere."""

    ratio: float = 2.0


@dataclass
class DemoSpeedupConfig:
    """DemoSpeedup's settings (``recipes/demospeedup.py``, :mod:`autospeed_rl.demospeedup`)."""

    proxy_head: str = "flow"  # the proxy policy that is sampled: flow | diffusion
    samples: int = 10  # chunks sampled per demonstration step (DemoSpeedup's ALOHA: 10)
    # the KDE's bandwidth in units of each action dim's standard deviation: DemoSpeedup's
    # code uses h = 1 in (a - mean) / (2 std), i.e. 2.0 here
    bandwidth: float = 2.0
    min_cluster_size: int = 5
    casual_factor: int = 4
    precise_factor: int = 2


@dataclass
class FrontierConfig:
    """``recipes/frontier.py``'s points beside vanilla, AutoSpeed as configured and the
    expert at full speed (see :func:`~autospeed_rl.frontier.frontier_points`)."""

    seeds: list[int] = field(default_factory=lambda: [0])  # training seeds (data and weights)
    constant_ratios: list[float] = field(default_factory=lambda: [1.5, 2.0, 2.5, 3.0, 4.0])
    w: list[float] = field(default_factory=list)  # AutoSpeed at each style constant
    ratio_sets: list[list[float]] = field(default_factory=list)  # AutoSpeed at each ratio set
    # AutoSpeed under other settings of its own: {name: [autospeed.key=value, ...]}
    variants: dict[str, list[str]] = field(default_factory=dict)
    demospeedup: bool = True


@dataclass
class DeployConfig:
    """``recipes/deploy_sim.py``: each run driven by a
    :class:`~autospeed_rl.deploy.ChunkRunner` whose chunks take these many control periods
    to predict while the simulator goes on, in each mode."""

    latencies: list[float] = field(default_factory=lambda: [0.0, 1.0, 2.5, 5.0])
    modes: list[str] = field(default_factory=lambda: ["async", "sync"])  # async | sync


@dataclass
class TrainConfig:
    steps: int = MISSING
    batch_size: int = 256
    lr: float = 3.0e-4
    log_every: int = 100
    checkpoint_every: int = 1000
    init_from: str | None = None  # a checkpoint whose policy weights start the run
    device: str = "auto"  # where the policy trains: auto (a GPU if torch sees one) | cpu | cuda
    # torch.compile the policy's tensor modules (autospeed_rl.acceleration; docs/benchmarks.md)
    compile: bool = False
    precision: str = "fp32"  # the loss's forward: fp32 | bf16 (autocast) | fp16 (a GPU's)


@dataclass
class ExecutionConfig:
    """How a trained policy is executed (see ``makers.make_execution``)."""

    window: int | None = None
    decay: float = 0.01
    ratio_rule: str = "argmax"
    ratio_quantile: float = 0.5
    max_speed_change: float | None = None


@dataclass
class EvalConfig:
    episodes: int = MISSING  # per task
    seed: int = MISSING
    max_steps: int = 500
    high_gain: bool = False  # ALOHA: evaluate once more with env.high_gain=true
    allow_incomplete: bool = False  # evaluate a checkpoint short of its train.steps
    workers: int = 1  # workers the episodes are dealt out to (the results are the same)
    # with workers > 1: processes | ray (eval.ray_address: null starts a local Ray)
    engine: str = "processes"
    ray_address: str | None = None


@dataclass
class RecipeConfig:
    """The schema of ``recipes/configs/*.yaml``."""

    seed: int = MISSING
    out_dir: str = MISSING
    progress: bool = True
    method: str = "autospeed"  # what train.py and evaluate.py run
    methods: list[str] = field(default_factory=lambda: ["vanilla", "autospeed"])  # compare.py
    env: EnvConfig = field(default_factory=EnvConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    autospeed: AutoSpeedConfig = field(default_factory=AutoSpeedConfig)
    constant: ConstantConfig = field(default_factory=ConstantConfig)
    demospeedup: DemoSpeedupConfig = field(default_factory=DemoSpeedupConfig)
    frontier: FrontierConfig = field(default_factory=FrontierConfig)
    deploy: DeployConfig = field(default_factory=DeployConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


_CHOICES = {
    "method": METHODS,
    "env.name": ENVS,
    "data.source": DATA_SOURCES,
    "model.head": POLICY_HEADS,
    "model.image.normalize": ("dataset", "imagenet"),
    "data.render_quality": RENDER_QUALITIES,
    "autospeed.error_space": ERROR_SPACES,
    "autospeed.out_of_bounds": OUT_OF_BOUNDS,
    "execution.ratio_rule": RATIO_RULES,
    "demospeedup.proxy_head": ("flow", "diffusion"),
    "eval.engine": ("processes", "ray"),
    "train.device": DEVICE_CHOICES,
    "train.precision": PRECISIONS,
}
_AT_LEAST_ONE = (
    "data.num_demos",
    "data.max_steps",
    "data.oversample",
    "model.horizon",
    "train.steps",
    "train.batch_size",
    "eval.workers",
    "train.log_every",
    "train.checkpoint_every",
    "eval.episodes",
    "eval.max_steps",
    "demospeedup.casual_factor",
    "demospeedup.precise_factor",
)


def check_config(cfg: DictConfig) -> None:
    """Refuses values outside their choices and combinations that cannot run, naming the keys."""
    for key, choices in _CHOICES.items():
        value = OmegaConf.select(cfg, key)
        if value not in choices:
            raise ValueError(f"{key} must be one of {choices}, got {value!r}.")
    for key in _AT_LEAST_ONE:
        if OmegaConf.select(cfg, key) < 1:
            raise ValueError(f"{key} must be >= 1, got {OmegaConf.select(cfg, key)}.")
    image = cfg.model.image
    if image.shift < 0:
        raise ValueError(f"model.image.shift must be >= 0 pixels, got {image.shift}.")
    try:
        check_backbone_options(image.encoder, image.features, image.batch_norm)
    except ValueError as error:
        raise ValueError(
            f"model.image.encoder={image.encoder!r}, features={image.features} and batch_norm="
            f"{image.batch_norm!r}: {error}"
        ) from None
    if not cfg.data.cameras and (
        cfg.data.image_size is not None or cfg.data.render_quality != "full"
    ):
        raise ValueError(
            f"data.image_size={cfg.data.image_size} and data.render_quality="
            f"{cfg.data.render_quality!r} set how data.cameras are rendered, and data.cameras "
            "is empty."
        )
    if cfg.data.source == "imported" and cfg.data.cameras:
        raise ValueError(
            f"data.cameras={list(cfg.data.cameras)} records a scripted collection's cameras; "
            "imported data holds the cameras it was imported with (model.image.cameras "
            "chooses among them)."
        )
    size = cfg.data.image_size
    if size is not None and (len(size) != 2 or min(size) < 1):
        raise ValueError(f"data.image_size must be [height, width] >= 1 or null, got {list(size)}.")
    if not cfg.train.lr >= 0:
        raise ValueError(f"train.lr must be >= 0, got {cfg.train.lr}.")
    if not math.isfinite(cfg.autospeed.w):
        raise ValueError(f"autospeed.w must be finite, got {cfg.autospeed.w}.")
    if not all(cells >= 1 for cells in cfg.autospeed.ratio_cells):
        raise ValueError(
            f"autospeed.ratio_cells must be sizes >= 1 (or [] for a linear head), got "
            f"{list(cfg.autospeed.ratio_cells)}."
        )
    every = cfg.autospeed.rescore_every
    if every is not None and every < 1:
        raise ValueError(f"autospeed.rescore_every must be >= 1 or null, got {every}.")
    if cfg.autospeed.scorer not in SCORERS:
        raise ValueError(
            f"autospeed.scorer must be one of {SCORERS}, got {cfg.autospeed.scorer!r}."
        )
    if cfg.autospeed.oracle_smoothing < 0:
        raise ValueError(
            f"autospeed.oracle_smoothing must be >= 0, got {cfg.autospeed.oracle_smoothing}."
        )
    if cfg.autospeed.oracle_smoothing and cfg.autospeed.scorer != "oracle":
        raise ValueError(
            "autospeed.oracle_smoothing smooths the oracle's errors: it needs "
            f"autospeed.scorer=oracle (got {cfg.autospeed.scorer!r})."
        )
    if cfg.autospeed.scorer == "oracle":
        if cfg.autospeed.oracle_folds < 2:
            raise ValueError(
                "autospeed.oracle_folds must be >= 2 (each fold's errors come from an oracle "
                f"trained on the others), got {cfg.autospeed.oracle_folds}."
            )
        if every is not None:
            raise ValueError(
                "autospeed.scorer=oracle selects from errors computed once, before training: "
                f"autospeed.rescore_every={every} would rescore them with the policy; set null."
            )
        if cfg.model.head in ("diffusion", "flow") and cfg.autospeed.average > 0:
            raise ValueError(
                "autospeed.scorer=oracle: the average stage trains on the policy's own errors "
                f"of every candidate; set autospeed.average=0 (got {cfg.autospeed.average})."
            )
    if not (math.isfinite(cfg.constant.ratio) and cfg.constant.ratio > 0):
        raise ValueError(f"constant.ratio must be finite and > 0, got {cfg.constant.ratio}.")
    if cfg.demospeedup.samples < 2 or cfg.demospeedup.min_cluster_size < 2:
        raise ValueError(
            "demospeedup.samples and demospeedup.min_cluster_size must be >= 2, got "
            f"{cfg.demospeedup.samples} and {cfg.demospeedup.min_cluster_size}."
        )
    if not (math.isfinite(cfg.demospeedup.bandwidth) and cfg.demospeedup.bandwidth > 0):
        raise ValueError(f"demospeedup.bandwidth must be > 0, got {cfg.demospeedup.bandwidth}.")
    _check_frontier(cfg)
    _check_deploy(cfg)
    methods = list(cfg.methods)
    unknown = [m for m in methods if m not in METHODS]
    if unknown or len(set(methods)) != len(methods) or "vanilla" not in methods:
        raise ValueError(
            f"methods must be distinct names from {METHODS} including vanilla (the baseline of "
            f"every comparison), got {methods}."
        )
    scripted = cfg.data.source in ("metaworld", "aloha", "libero")
    if scripted and not cfg.env.tasks:
        raise ValueError(f"data.source={cfg.data.source!r} collects env.tasks: name at least one.")
    if scripted and cfg.env.name != cfg.data.source:
        raise ValueError(
            f"data.source={cfg.data.source!r} collects in the {cfg.data.source} simulator, but "
            f"env.name={cfg.env.name!r} would evaluate in another: set env.name="
            f"{cfg.data.source}, or data.source=imported for data of another origin."
        )
    collections = {
        "metaworld": (
            DemoSettings,
            "a Meta-World collection; the human pace's fields are data.human.*",
        ),
        "aloha": (AlohaDemoSettings, "an ALOHA collection"),
        "libero": (DemoSettings, "a LIBERO collection; the human pace's fields are data.human.*"),
    }
    if cfg.data.source in collections:
        settings, what = collections[cfg.data.source]
        try:  # the collection's own checks, before anything runs
            settings.from_config(cfg)
        except ValueError as error:
            raise ValueError(f"data ({what}): {error}") from None


def _check_deploy(cfg: DictConfig) -> None:
    """deploy_sim.py's latencies (finite, >= 0, distinct) and modes (async, sync)."""
    latencies = [float(v) for v in cfg.deploy.latencies]
    bad = [v for v in latencies if not (math.isfinite(v) and v >= 0)]
    if not latencies or bad or len(set(latencies)) != len(latencies):
        raise ValueError(
            "deploy.latencies must be distinct, finite and >= 0 control periods, and at least "
            f"one, got {latencies}."
        )
    modes = list(cfg.deploy.modes)
    if not modes or len(set(modes)) != len(modes) or not set(modes) <= {"async", "sync"}:
        raise ValueError(f"deploy.modes must be distinct, of async and sync, got {modes}.")


def _check_frontier(cfg: DictConfig) -> None:
    """frontier.py's sweeps, each on its own (:func:`check_frontier_sweeps` checks them
    against the configured AutoSpeed, which a run's overrides change)."""
    frontier = cfg.frontier
    seeds = list(frontier.seeds)
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"frontier.seeds must be distinct and at least one, got {seeds}.")
    for key in ("constant_ratios", "w"):
        values = list(frontier[key])
        if len(set(values)) != len(values):
            raise ValueError(f"frontier.{key} must be distinct, got {values}.")
    try:
        check_ratios(frontier.constant_ratios or [1.0])
        sets = [check_ratios(ratios) for ratios in frontier.ratio_sets]
    except ValueError as error:
        raise ValueError(f"frontier: {error}") from None
    if len(set(sets)) != len(sets):
        raise ValueError(f"frontier.ratio_sets must be distinct, got {[list(s) for s in sets]}.")
    for name, overrides in frontier.variants.items():
        bad = [o for o in overrides if not (o.startswith("autospeed.") and "=" in o)]
        plain = name.replace("_", "").replace("-", "").isalnum()
        if bad or not overrides or not plain or name.endswith("high_gain"):
            raise ValueError(
                f"frontier.variants.{name}: a name of letters, digits, - and _ (not ending in "
                "high_gain, the second controller's suffix) with a non-empty "
                "list of autospeed.key=value overrides (only AutoSpeed's own settings: the "
                f"data, budget and evaluation are the frontier's), got {list(overrides)}."
            )


def check_frontier_sweeps(cfg: DictConfig) -> None:
    """Raises ValueError unless each AutoSpeed point of ``cfg.frontier`` makes a valid run:
    each ``w`` with the configured ratio set, each ratio set with the configured ``w`` (a
    valid cost), each variant's settings checked as any config's."""
    frontier = cfg.frontier
    try:
        for w in frontier.w:
            check_cost_denominator(cfg.autospeed.ratios, cfg.model.horizon, w)
        for ratios in frontier.ratio_sets:
            check_cost_denominator(ratios, cfg.model.horizon, cfg.autospeed.w)
    except ValueError as error:
        raise ValueError(f"frontier: {error}") from None
    for name, overrides in frontier.variants.items():
        try:
            check_config(_on_schema(cfg, OmegaConf.from_dotlist(list(overrides))))
        except ValueError as error:
            raise ValueError(f"frontier.variants.{name}: {error}") from None


def make_config(path: str | Path, overrides: Sequence[str] = ()) -> DictConfig:
    """A YAML file and dotted ``key=value`` overrides on :class:`RecipeConfig`, checked and
    resolved.

    Raises:
        ValueError: an unknown key, a value of the wrong type, a missing required key (each
            named with the file), or what :func:`check_config` refuses.

    Examples:
        >>> cfg = make_config("recipes/configs/metaworld_quick.yaml", ["train.steps=5"])
        >>> cfg.train.steps, cfg.execution.ratio_rule
        (5, 'argmax')
        >>> try:
        ...     make_config("recipes/configs/metaworld_quick.yaml", ["train.stpes=5"])
        ... except ValueError as error:
        ...     print(error)  # doctest: +ELLIPSIS
        recipes/configs/metaworld_quick.yaml: Key 'stpes' not in 'TrainConfig'... (train.stpes)
    """
    bad = [o for o in overrides if "=" not in o]
    if bad:
        raise ValueError(f"overrides must be key=value, got {bad}.")
    cfg = _on_schema(OmegaConf.load(path), OmegaConf.from_dotlist(list(overrides)), where=path)
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        raise ValueError(f"{path}: the config lacks {missing}.")
    OmegaConf.resolve(cfg)
    check_config(cfg)
    return cfg


def config_of(values: dict) -> DictConfig:
    """The checked config of a plain dict (as a checkpoint stores it)."""
    cfg = _on_schema(values)
    check_config(cfg)
    return cfg


def _on_schema(*sources, where: str | Path | None = None) -> DictConfig:
    """``sources`` merged onto :class:`RecipeConfig`; omegaconf's refusal as a ValueError
    naming the key (and ``where`` the sources came from)."""
    try:
        return OmegaConf.merge(OmegaConf.structured(RecipeConfig), *sources)
    except OmegaConfBaseException as error:
        prefix = "" if where is None else f"{where}: "
        raise ValueError(f"{prefix}{str(error).splitlines()[0]} ({error.full_key})") from None


def load_config(argv: Sequence[str] | None = None, *, description: str = "") -> DictConfig:
    """Parses ``--config FILE [key=value ...]`` into :func:`make_config`'s config."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--config", required=True, help="an omegaconf YAML file")
    parser.add_argument("overrides", nargs="*", help="dotted key=value overrides")
    args = parser.parse_args(argv)
    try:
        return make_config(args.config, args.overrides)
    except ValueError as error:
        parser.error(str(error))


#: What a resumed run may change (a key or a section): they do not alter what it trains.
#: ``train.steps`` may grow (the schedule's stages keep their steps, the last one goes on;
#: see :class:`~autospeed_rl.objectives.AutoSpeedSchedule`); ``train.init_from`` is only read
#: by a new run; ``data.dir`` may move, the dataset's meta.json being compared on its own;
#: ``methods`` is compare.py's choice of runs, ``constant.ratio`` part of the speed spec and
#: ``demospeedup`` of the dataset it makes (a change of either is refused on its own);
#: ``frontier`` is frontier.py's choice of runs; ``train.device``, ``compile`` and
#: ``precision`` decide how its steps are computed, not what they compute.
RESUME_MAY_CHANGE = (
    "progress",
    "out_dir",
    "methods",
    "constant",
    "demospeedup",
    "frontier",
    "deploy",
    "train.steps",
    "train.log_every",
    "train.checkpoint_every",
    "train.init_from",
    "train.device",
    "train.compile",
    "train.precision",
    "data.dir",
    "env",
    "eval",
    "execution",
)


def resume_changes(saved: dict, cfg: DictConfig) -> list[str]:
    """``"key: saved -> now"`` for each key whose value ``cfg`` changes from a run's saved
    config, except :data:`RESUME_MAY_CHANGE` and, for a method with one ratio (vanilla,
    constant: no selection, no ratio head), the ``autospeed`` section; empty when ``cfg`` may
    resume the run."""
    old = _flat(OmegaConf.to_container(config_of(saved), resolve=True))
    new = _flat(OmegaConf.to_container(cfg, resolve=True))
    unused = RESUME_MAY_CHANGE + (("autospeed",) if cfg.method != "autospeed" else ())

    def may_change(key: str) -> bool:
        return any(key == name or key.startswith(f"{name}.") for name in unused)

    return [
        f"{key}: {old.get(key)!r} -> {new.get(key)!r}"
        for key in sorted(old.keys() | new.keys())
        if old.get(key) != new.get(key) and not may_change(key)
    ]


def _flat(values: dict, prefix: str = "") -> dict:
    """``{"train.lr": 3e-4, ...}`` of a nested dict."""
    flat = {}
    for key, value in values.items():
        if isinstance(value, dict):
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat
