"""RatioHead: a classifier over the speed ratios, reading a policy's latent features."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from autospeed_rl.keys import FEATURES_KEY, RATIO_KEY, RATIO_LOGITS_KEY
from autospeed_rl.retiming import check_ratios

__all__ = ["RatioClassifier", "RatioHead"]


class RatioClassifier(nn.Module):
    """An MLP from features ``[*B, F]`` to logits ``[*B, M]`` and the arg-max ratio ``[*B, 1]``."""

    def __init__(
        self, in_features: int, ratios: Sequence[float], *, num_cells: Sequence[int] = (128,)
    ) -> None:
        super().__init__()
        ratios = check_ratios(ratios)
        self.mlp = MLP(
            in_features=in_features,
            out_features=len(ratios),
            num_cells=list(num_cells),
            activation_class=nn.ReLU,
        )
        self.register_buffer("ratios", torch.tensor(ratios))

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self.mlp(features)
        ratio = self.ratios[logits.argmax(-1)].unsqueeze(-1).to(features.dtype)
        return logits, ratio


class RatioHead(TensorDictModule):
    r"""The ratio head of AutoSpeed as a TensorDictModule.

    A lightweight classifier over the ``M`` speed ratios of the training set,
    reading a chunk policy's latent features. :class:`~autospeed_rl.objectives.AutoSpeedLoss`
    trains it with cross-entropy towards the selected candidate ``m*``; at execution its
    arg-max ratio tells :class:`NonlinearTemporalAggregation` how fast the chunk runs.

    Reads ``in_key`` ``[*B, F]``; writes ``logits_key`` ``[*B, M]`` and ``ratio_key``
    ``[*B, 1]`` (the ratio of the arg-max class, in the features' dtype).

    Args:
        in_features: the feature size ``F``.
        ratios: the ``M`` speed ratios, in the candidates' order.

    Keyword Args:
        num_cells: hidden layer sizes. Defaults to ``(128,)``.
        in_key: defaults to ``"features"``.
        logits_key: defaults to ``("autospeed", "ratio_logits")``.
        ratio_key: defaults to ``("autospeed", "ratio")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> head = RatioHead(8, [0.8, 1.0, 1.5])
        >>> td = head(TensorDict({"features": torch.randn(4, 8)}, [4]))
        >>> td["autospeed", "ratio_logits"].shape, td["autospeed", "ratio"].shape
        (torch.Size([4, 3]), torch.Size([4, 1]))
    """

    def __init__(
        self,
        in_features: int,
        ratios: Sequence[float],
        *,
        num_cells: Sequence[int] = (128,),
        in_key: NestedKey = FEATURES_KEY,
        logits_key: NestedKey = RATIO_LOGITS_KEY,
        ratio_key: NestedKey = RATIO_KEY,
    ) -> None:
        super().__init__(
            RatioClassifier(in_features, ratios, num_cells=num_cells),
            in_keys=[in_key],
            out_keys=[logits_key, ratio_key],
        )

    @property
    def ratios(self) -> torch.Tensor:
        return self.module.ratios
