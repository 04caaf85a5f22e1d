"""ACT (torchrl's ``ACTModel``) as an AutoSpeed chunk policy."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data.vla import ACTION_CHUNK_KEY, OBSERVATION_KEY
from torchrl.modules.models import ACTModel

from autospeed_rl.errors import CandidateScorer, RegressionScorer
from autospeed_rl.keys import FEATURES_KEY, TASK_KEY
from autospeed_rl.modules.chunk_policy import StateNormalizer, observation_features
from autospeed_rl.modules.image_encoders import CameraEncoder

__all__ = ["ACTChunkPolicy"]


class ACTChunkPolicy(TensorDictModuleBase):
    r"""ACT's CVAE transformer (:class:`~torchrl.modules.models.ACTModel`) as a chunk policy.

    **Execution** (``forward``): the latent is the prior mean ``z = 0``, as in ACT; the
    policy writes the chunk ``[*B, H, D]`` and, for the ratio head, the decoder's
    features ``[*B, hidden_dim]`` (the mean of its ``H`` output tokens).

    **Training under** :class:`~autospeed_rl.objectives.AutoSpeedLoss`: the CVAE's
    posterior needs the target chunk, and the target is what selection picks. The loss
    selects with the prior prediction, the chunk that is executed: ``E_m`` is the MSE
    between the ``z = 0`` chunk and candidate ``m`` (the paper's composite cost), and
    :meth:`conditional_loss` then trains the CVAE on the selected candidate alone, ACT's
    own loss ``L1(decode(z ~ q(z | o, a*)), a*) + kl_weight KL(q || N(0, I))``. Selecting
    with the posterior instead would be circular: ``q(z | o, a_m)`` encodes each
    candidate itself, so every candidate would be reconstructed from its own latent and
    the errors would measure how well the CVAE auto-encodes a chunk, not how predictable
    it is from the observation; it would also cost ``M`` encoder and decoder passes. The
    ratio head's gradient reaches the decoder through the ``z = 0`` features, which ACT
    otherwise never trains directly.

    Dropout: the loss scores the candidates with the training-mode prior chunk, so ACT's
    dropout perturbs the selection itself (a noisier choice, a lower ratio-head accuracy);
    vanilla ACT needs the dropout to generalise, so the configs keep ACT's 0.1.

    Observations are normalised by ``obs_loc`` / ``obs_scale``; a multi-task policy
    appends the task's one-hot code to the observation, and a ``camera_encoder`` its
    cameras' features (torchrl's ``ACTModel`` reads one observation vector, so each camera
    enters as its pooled features rather than as ACT's grid of feature-map tokens).
    Actions are not normalised (ACT's sim tasks command joint angles of order 1 and
    grippers in ``[0, 1]``).

    Reads ``observation_key`` ``[*B, obs_dim]`` (and ``task_key`` when ``task_count > 1``,
    and the camera encoder's ``("pixels", camera)``); writes ``chunk_key`` ``[*B, H, D]``
    and ``features_key`` ``[*B, hidden_dim]``.

    Args:
        obs_dim, action_dim, horizon: sizes of the state, the action and the chunk.

    Keyword Args:
        hidden_dim, nheads, num_encoder_layers, num_decoder_layers, latent_dim, dropout,
            dim_feedforward: :class:`~torchrl.modules.models.ACTModel`'s. Its defaults
            (256, 8, 4, 7, 32, 0.1) are the paper's size.
        kl_weight: ``beta`` of the KL term. Defaults to 10 (ACT's).
        task_count: tasks of a multi-task policy (0 or 1: single task).
        obs_loc, obs_scale: ``[obs_dim]`` normalisation statistics. Defaults: 0 and 1.
        obs_dims: the state dims the policy reads (None: all); see
            :class:`~autospeed_rl.modules.StateNormalizer`.
        camera_encoder: a :class:`~autospeed_rl.modules.CameraEncoder` of the cameras the
            policy sees (None: state only).
        observation_key, task_key, chunk_key, features_key: the keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = ACTChunkPolicy(14, 4, 8, hidden_dim=32, nheads=2, num_encoder_layers=1,
        ...                         num_decoder_layers=1)
        >>> td = policy(TensorDict({"observation": torch.randn(3, 14)}, [3]))
        >>> td["vla_action", "chunk"].shape, td["features"].shape
        (torch.Size([3, 8, 4]), torch.Size([3, 32]))
        >>> policy.conditional_loss(td, torch.randn(3, 8, 4), None).shape
        torch.Size([3])
    """

    is_generative = False
    #: A CVAE trains on one target at a time: not on the mean over candidates ("average").
    averages_candidates = False

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        horizon: int,
        *,
        hidden_dim: int = 256,
        nheads: int = 8,
        num_encoder_layers: int = 4,
        num_decoder_layers: int = 7,
        latent_dim: int = 32,
        dropout: float = 0.1,
        dim_feedforward: int | None = None,
        kl_weight: float = 10.0,
        task_count: int = 0,
        obs_loc: torch.Tensor | None = None,
        obs_scale: torch.Tensor | None = None,
        obs_dims: Sequence[int] | None = None,
        camera_encoder: CameraEncoder | None = None,
        observation_key: NestedKey = OBSERVATION_KEY,
        task_key: NestedKey = TASK_KEY,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        features_key: NestedKey = FEATURES_KEY,
    ) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.horizon = int(obs_dim), int(action_dim), int(horizon)
        self.task_count = int(task_count) if task_count > 1 else 0
        self.feature_dim = int(hidden_dim)
        self.kl_weight = float(kl_weight)
        self.observation_key, self.task_key = observation_key, task_key
        self.chunk_key, self.features_key = chunk_key, features_key
        self.normalizer = StateNormalizer(
            obs_dim,
            task_count=self.task_count,
            task_encoding="onehot",
            obs_loc=obs_loc,
            obs_scale=obs_scale,
            obs_dims=obs_dims,
        )
        self.camera_encoder = camera_encoder
        cameras = [] if camera_encoder is None else list(camera_encoder.in_keys)
        image_features = 0 if camera_encoder is None else camera_encoder.out_features
        self.model = ACTModel(
            self.normalizer.out_features + image_features,
            action_dim,
            horizon,
            hidden_dim=hidden_dim,
            nheads=nheads,
            num_encoder_layers=num_encoder_layers,
            num_decoder_layers=num_decoder_layers,
            latent_dim=latent_dim,
            dropout=dropout,
            dim_feedforward=dim_feedforward,
        )
        self.in_keys = [observation_key] + ([task_key] if self.task_count else []) + cameras
        self.out_keys = [chunk_key, features_key]

    @property
    def compile_targets(self) -> list[str]:
        """The submodules that compute on plain tensors, for
        :func:`~autospeed_rl.acceleration.compile_policy`: ACT's transformer layers, one by
        one (the decoder as a whole carries the hook that reads its tokens, and a compiled
        module recompiles for each new hook), and a camera encoder's backbone."""
        model = self.model
        layers = [
            f"model.{stack}.layers.{i}"
            for stack, module in (
                ("cvae_encoder", model.cvae_encoder),
                ("transformer_decoder", model.transformer_decoder),
            )
            for i in range(len(module.layers))
        ]
        return layers + ([] if self.camera_encoder is None else ["camera_encoder.backbone"])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._prior(tensordict, self._model_input(tensordict))

    def _prior(self, tensordict: TensorDictBase, observation: torch.Tensor) -> TensorDictBase:
        """Writes the prior chunk and features of the model input ``observation``."""
        # ACTModel returns the chunk, not the decoder's tokens the ratio head reads: a hook
        # held for this one pass catches them (nothing outlives the call)
        decoded: list[torch.Tensor] = []
        hook = self.model.transformer_decoder.register_forward_hook(
            lambda module, args, output: decoded.append(output)
        )
        try:
            chunk, _, _ = self.model(observation)
        finally:
            hook.remove()
        features = decoded[-1].mean(-2).reshape(*observation.shape[:-1], self.feature_dim)
        tensordict.set(self.chunk_key, chunk)
        tensordict.set(self.features_key, features)
        return tensordict

    def candidate_scorer(
        self,
        tensordict: TensorDictBase,
        *,
        error_space: str = "action",
        delta_dims: Sequence[int] | None = None,
    ) -> CandidateScorer:
        """The candidate scorer of a batch: the prior chunk (:meth:`forward`, run once)
        against each candidate in ``error_space``, and :meth:`conditional_loss` on the
        selected one. Writes the chunk and the features into ``tensordict``."""
        # the model input once: the CVAE loss on the selected candidate sees the same
        # (randomly shifted) images as the selection
        observation = self._model_input(tensordict)
        prediction = self._prior(tensordict, observation).get(self.chunk_key)
        return _ACTScorer(self, observation, prediction, error_space, delta_dims)

    def conditional_loss(
        self, tensordict: TensorDictBase, target: torch.Tensor, pad: torch.Tensor | None
    ) -> torch.Tensor:
        """``[*B]`` ACT's loss on ``target`` ``[*B, H, D]``: L1 over valid steps + beta KL.

        ``pad`` ``[*B, H]`` (True: past the demonstration's end) or None.
        """
        return self._conditional_loss(self._model_input(tensordict), target, pad)

    def _conditional_loss(
        self, observation: torch.Tensor, target: torch.Tensor, pad: torch.Tensor | None
    ) -> torch.Tensor:
        expected = observation.shape[:-1] + (self.horizon, self.action_dim)
        if target.shape != expected:
            raise ValueError(
                f"{type(self).__name__}: the target chunk must be shaped {tuple(expected)}, "
                f"got {tuple(target.shape)}."
            )
        chunk, mu, log_var = self.model(observation, target)
        l1 = F.l1_loss(chunk, target, reduction="none").mean(-1)
        if pad is None:
            reconstruction = l1.mean(-1)
        else:
            valid = (~pad).to(l1.dtype)
            reconstruction = (l1 * valid).sum(-1) / valid.sum(-1).clamp(min=1)
        kl = -0.5 * (1 + log_var - mu.pow(2) - log_var.exp()).sum(-1)
        return reconstruction + self.kl_weight * kl

    def _model_input(self, tensordict: TensorDictBase) -> torch.Tensor:
        return observation_features(self, self.normalizer, tensordict)


class _ACTScorer(RegressionScorer):
    """Scores like a regression policy; trains the CVAE on the selected target alone."""

    def __init__(self, policy, observation, prediction, error_space, delta_dims) -> None:
        super().__init__(
            prediction, error_space=error_space, delta_dims=delta_dims, chunk_key=policy.chunk_key
        )
        self.policy, self.observation = policy, observation

    def loss(self, target, pad, ratio):
        return self.policy._conditional_loss(self.observation, target, pad)
