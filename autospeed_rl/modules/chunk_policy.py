"""A chunk policy for state (and camera) observations: encoders, trunk, decoupled action head
(BAKU's shape)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.vla import ACTION_CHUNK_KEY, OBSERVATION_KEY
from torchrl.modules import MLP

from autospeed_rl.errors import CandidateScorer, RegressionScorer
from autospeed_rl.keys import FEATURES_KEY, TASK_KEY
from autospeed_rl.modules.image_encoders import CameraEncoder

__all__ = [
    "ChunkPolicy",
    "RegressionHead",
    "StateEncoder",
    "StateNormalizer",
    "observation_features",
    "observation_stats",
    "read_state",
]


def observation_stats(
    observations: torch.Tensor, *, min_scale: float = 1e-6
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension ``(loc, scale)`` of a dataset's observations ``[N, obs_dim]``.

    ``scale`` is the standard deviation, or 1 where it is below ``min_scale``: constant
    dims (Meta-World pads its observation with zeros) normalise to 0 instead of dividing
    by zero.
    """
    flat = observations.reshape(-1, observations.shape[-1]).to(torch.float64)
    loc, scale = flat.mean(0), flat.std(0, correction=0)
    scale = torch.where(scale < min_scale, torch.ones_like(scale), scale)
    return loc.float(), scale.float()


class StateNormalizer(nn.Module):
    """Normalises a state ``[*B, obs_dim]`` and appends the task encoding: ``[*B, out_features]``.

    Args:
        obs_dim: the state size.

    Keyword Args:
        task_count: number of tasks (0: single task, no task input).
        task_encoding: ``"learned"`` (an ``nn.Embedding`` of ``task_dim``) or ``"onehot"``.
        task_dim: size of a learned task embedding.
        obs_loc, obs_scale: ``[obs_dim]`` normalisation statistics (buffers; see
            :func:`observation_stats`). Defaults: 0 and 1.
        obs_dims: the indices of the state dims the policy reads, in that order (None: all).
            ALOHA's state holds joint velocities: they read back the last command's
            tracking error, and a policy executed faster than its demonstrations sees
            them out of distribution; ACT's own policy reads joint positions only.
    """

    def __init__(
        self,
        obs_dim: int,
        *,
        task_count: int = 0,
        task_encoding: str = "learned",
        task_dim: int = 32,
        obs_loc: torch.Tensor | None = None,
        obs_scale: torch.Tensor | None = None,
        obs_dims: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        if task_encoding not in ("learned", "onehot"):
            raise ValueError(f"task_encoding must be 'learned' or 'onehot', got {task_encoding!r}.")
        self.obs_dim = int(obs_dim)
        self.task_count = int(task_count)
        self.task_encoding = task_encoding
        loc = torch.zeros(obs_dim) if obs_loc is None else torch.as_tensor(obs_loc).float()
        scale = torch.ones(obs_dim) if obs_scale is None else torch.as_tensor(obs_scale).float()
        for name, value in (("obs_loc", loc), ("obs_scale", scale)):
            if value.shape != (obs_dim,):
                raise ValueError(f"{name} must be shaped ({obs_dim},), got {tuple(value.shape)}.")
        if (scale <= 0).any():
            raise ValueError("obs_scale must be > 0 everywhere.")
        self.register_buffer("obs_loc", loc)
        self.register_buffer("obs_scale", scale)
        index = None
        if obs_dims is not None:
            dims = [int(i) for i in obs_dims]
            if not dims or len(set(dims)) != len(dims):
                raise ValueError(f"obs_dims must list distinct state dims, got {list(obs_dims)}.")
            outside = [i for i in dims if not 0 <= i < obs_dim]
            if outside:
                raise ValueError(
                    f"obs_dims must lie in [0, {obs_dim}) (obs_dim={obs_dim}), got {outside}."
                )
            index = torch.tensor(dims)
        # not saved: the policy's constructor arguments say which dims it reads
        self.register_buffer("obs_index", index, persistent=False)
        task_features = 0
        if self.task_count and task_encoding == "learned":
            self.task_embedding = nn.Embedding(self.task_count, task_dim)
            task_features = task_dim
        elif self.task_count:
            task_features = self.task_count
        read = self.obs_dim if index is None else len(index)
        self.out_features = read + task_features

    @property
    def obs_dims(self) -> list[int] | None:
        """The state dims read, in order (None: all)."""
        return None if self.obs_index is None else self.obs_index.tolist()

    def forward(self, observation: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        x = (observation - self.obs_loc) / self.obs_scale
        if self.obs_index is not None:
            x = x.index_select(-1, self.obs_index)
        if self.task_count:
            if task.shape[-1:] == (1,) and task.dim() == observation.dim():
                task = task.squeeze(-1)
            task = task.long()
            if task.shape != observation.shape[:-1]:
                raise ValueError(
                    f"the task id must be shaped {tuple(observation.shape[:-1])} (or with a "
                    f"trailing 1), got {tuple(task.shape)}."
                )
            if task.numel() and (task.min() < 0 or task.max() >= self.task_count):
                raise ValueError(
                    f"task ids must lie in [0, {self.task_count}), got range "
                    f"[{int(task.min())}, {int(task.max())}]."
                )
            if self.task_encoding == "learned":
                encoding = self.task_embedding(task)
            else:
                encoding = F.one_hot(task, self.task_count).to(x.dtype)
            x = torch.cat([x, encoding], dim=-1)
        return x


class StateEncoder(StateNormalizer):
    """:class:`StateNormalizer` followed by an MLP embedding: ``[*B, hidden]``.

    Args:
        obs_dim: the state size.
        hidden: the output size.

    Keyword Args:
        task_count, task_encoding, task_dim, obs_loc, obs_scale, obs_dims: see
            :class:`StateNormalizer`.
    """

    def __init__(self, obs_dim: int, hidden: int, **kwargs) -> None:
        super().__init__(obs_dim, **kwargs)
        self.mlp = MLP(
            in_features=self.out_features,
            out_features=hidden,
            num_cells=[hidden],
            activation_class=nn.ReLU,
            activate_last_layer=True,
        )

    def forward(self, observation: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        return self.mlp(super().forward(observation, task))


def read_state(module, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
    """A state policy's ``(observation, task)``: its ``observation_key`` checked against its
    ``obs_dim``, and its ``task_key`` when it has a ``task_count`` (else None)."""
    owner = type(module).__name__
    observation = tensordict.get(module.observation_key, default=None)
    if observation is None:
        raise KeyError(f"{owner}: the observation {module.observation_key!r} is missing.")
    if observation.shape[-1:] != (module.obs_dim,):
        raise ValueError(
            f"{owner}: {module.observation_key!r} must be shaped [*B, {module.obs_dim}], got "
            f"{tuple(observation.shape)}."
        )
    if not module.task_count:
        return observation, None
    task = tensordict.get(module.task_key, default=None)
    if task is None:
        raise KeyError(
            f"{owner}: the task id {module.task_key!r} is missing (the policy was built with "
            f"task_count={module.task_count})."
        )
    return observation, task


def observation_features(module, state_encoder, tensordict: TensorDictBase) -> torch.Tensor:
    """``state_encoder`` of the state (:func:`read_state`), followed by the features of
    ``module.camera_encoder``'s cameras when it has one: ``[*B, F]``."""
    state = state_encoder(*read_state(module, tensordict))
    if module.camera_encoder is None:
        return state
    images = module.camera_encoder(tensordict)
    if images.shape[:-1] != state.shape[:-1]:
        raise ValueError(
            f"{type(module).__name__}: the cameras' batch {tuple(images.shape[:-1])} differs "
            f"from the observation's {tuple(state.shape[:-1])}."
        )
    return torch.cat([state, images], -1)


class RegressionHead(nn.Module):
    """An MLP from features ``[*B, F]`` to a chunk ``[*B, H, D]``."""

    def __init__(
        self, in_features: int, horizon: int, action_dim: int, *, num_cells: Sequence[int] = (256,)
    ) -> None:
        super().__init__()
        self.horizon, self.action_dim = int(horizon), int(action_dim)
        self.mlp = MLP(
            in_features=in_features,
            out_features=self.horizon * self.action_dim,
            num_cells=list(num_cells),
            activation_class=nn.ReLU,
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.mlp(features).unflatten(-1, (self.horizon, self.action_dim))


class ChunkPolicy(TensorDictModuleBase):
    r"""A chunk policy for state and camera observations, shaped like BAKU: encoders, trunk,
    action head.

    ``features = trunk(encoder(normalise(observation), task))`` and
    ``chunk = head(features)``; with a ``camera_encoder`` the trunk reads the cameras'
    features beside the state's, ``trunk([encoder(...), camera_encoder(images)])``.
    The features are written beside the chunk so that a
    :class:`~autospeed_rl.modules.RatioHead` can read them; the head is decoupled from
    the trunk so that a generative head (:class:`~autospeed_rl.modules.DiffusionHead`,
    :class:`~autospeed_rl.modules.FlowMatchingHead`) can take the regression head's place:
    ``forward`` then samples, and :meth:`draw` / :meth:`candidate_errors` give
    :class:`~autospeed_rl.objectives.AutoSpeedLoss` the per-candidate errors it selects on.
    :func:`~autospeed_rl.modules.make_chunk_policy` builds either kind.

    Reads ``observation_key`` ``[*B, obs_dim]`` (and ``task_key`` ``[*B]`` or ``[*B, 1]``
    when ``task_count > 0``, and the camera encoder's ``("pixels", camera)`` uint8
    ``[*B, 3, h, w]``); writes ``chunk_key`` ``[*B, H, D]`` and ``features_key``
    ``[*B, feature_dim]``.

    Args:
        obs_dim, action_dim, horizon: sizes of the state, the action and the chunk.

    Keyword Args:
        head: the action head, a module from features to ``[*B, H, D]``. Defaults to a
            :class:`RegressionHead`.
        hidden: encoder width. Defaults to 256.
        feature_dim: trunk output size. Defaults to 256.
        trunk_cells: trunk hidden sizes. Defaults to ``(256,)``.
        camera_encoder: a :class:`~autospeed_rl.modules.CameraEncoder` of the cameras the
            policy sees (None: state only).
        task_count, task_encoding, task_dim, obs_loc, obs_scale, obs_dims: see
            :class:`StateNormalizer`.
        observation_key, task_key, chunk_key, features_key: the keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = ChunkPolicy(obs_dim=39, action_dim=4, horizon=16, task_count=10)
        >>> td = TensorDict({"observation": torch.randn(8, 39), "task": torch.arange(8)}, [8])
        >>> td = policy(td)
        >>> td["vla_action", "chunk"].shape, td["features"].shape
        (torch.Size([8, 16, 4]), torch.Size([8, 256]))
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        horizon: int,
        *,
        head: nn.Module | None = None,
        hidden: int = 256,
        feature_dim: int = 256,
        trunk_cells: Sequence[int] = (256,),
        camera_encoder: CameraEncoder | None = None,
        task_count: int = 0,
        task_encoding: str = "learned",
        task_dim: int = 32,
        obs_loc: torch.Tensor | None = None,
        obs_scale: torch.Tensor | None = None,
        obs_dims: Sequence[int] | None = None,
        observation_key: NestedKey = OBSERVATION_KEY,
        task_key: NestedKey = TASK_KEY,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        features_key: NestedKey = FEATURES_KEY,
    ) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.horizon = int(obs_dim), int(action_dim), int(horizon)
        self.feature_dim = int(feature_dim)
        self.observation_key, self.task_key = observation_key, task_key
        self.chunk_key, self.features_key = chunk_key, features_key
        self.encoder = StateEncoder(
            obs_dim,
            hidden,
            task_count=task_count,
            task_encoding=task_encoding,
            task_dim=task_dim,
            obs_loc=obs_loc,
            obs_scale=obs_scale,
            obs_dims=obs_dims,
        )
        self.camera_encoder = camera_encoder
        cameras = [] if camera_encoder is None else list(camera_encoder.in_keys)
        self.trunk = MLP(
            in_features=hidden + (0 if camera_encoder is None else camera_encoder.out_features),
            out_features=self.feature_dim,
            num_cells=list(trunk_cells),
            activation_class=nn.ReLU,
            activate_last_layer=True,
        )
        self.head = RegressionHead(self.feature_dim, horizon, action_dim) if head is None else head
        self.in_keys = [observation_key] + ([task_key] if task_count else []) + cameras
        self.out_keys = [chunk_key, features_key]

    @property
    def task_count(self) -> int:
        return self.encoder.task_count

    @property
    def is_generative(self) -> bool:
        """Whether the head samples (and scores candidates on its denoising error)."""
        return hasattr(self.head, "candidate_errors")

    @property
    def compile_targets(self) -> list[str]:
        """The submodules that compute on plain tensors, for
        :func:`~autospeed_rl.acceleration.compile_policy`: the encoders, the trunk, and the
        regression head or a generative head's denoiser (its sampler loops in Python)."""
        cameras = [] if self.camera_encoder is None else ["camera_encoder.backbone"]
        head = "head.denoiser" if self.is_generative else "head"
        return ["encoder", *cameras, "trunk", head]

    def candidate_scorer(
        self,
        tensordict: TensorDictBase,
        *,
        error_space: str = "action",
        delta_dims: Sequence[int] | None = None,
    ) -> CandidateScorer:
        """Runs the encoder and trunk once for a batch and returns its candidate scorer.

        Regression: the predicted chunk against each candidate in ``error_space``
        (:class:`~autospeed_rl.errors.RegressionScorer`); generative: the head's denoising
        error under one draw per sample in ``error_space`` (its ``scorer``, a
        :class:`~autospeed_rl.modules.generative_heads.GenerativeScorer`). Writes the
        features into ``tensordict`` for the ratio head.
        """
        if not self.is_generative:
            prediction = self(tensordict).get(self.chunk_key)
            return RegressionScorer(
                prediction, error_space=error_space, delta_dims=delta_dims, chunk_key=self.chunk_key
            )
        features = self.features(tensordict)
        tensordict.set(self.features_key, features)
        return self.head.scorer(features, error_space=error_space, delta_dims=delta_dims)

    def features(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The latent features ``[*B, feature_dim]`` of the observations in ``tensordict``."""
        return self.trunk(observation_features(self, self.encoder, tensordict))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        features = self.features(tensordict)
        tensordict.set(self.chunk_key, self.head(features))
        tensordict.set(self.features_key, features)
        return tensordict
