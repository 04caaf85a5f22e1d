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

__all__ = ["RATIO_RULES", "RatioClassifier", "RatioHead", "ratio_from_logits"]

#: How the executed ratio is read off the classifier (see :func:`ratio_from_logits`).
RATIO_RULES = ("argmax", "expected", "quantile")


def ratio_from_logits(
    logits: torch.Tensor, ratios: torch.Tensor, rule: str = "argmax", quantile: float = 0.5
) -> torch.Tensor:
    r"""The ratio ``[*B, 1]`` that logits ``[*B, M]`` over the ``M`` ratios call for.

    - ``"argmax"``: the most likely ratio (the paper's);
    - ``"expected"``: ``sum_m p_m r_m`` with ``p = softmax(logits)``: a regression policy
      trained on selections that vary between similar states predicts about their mean
      speed, which this matches;
    - ``"quantile"``: the smallest ratio whose cumulative probability, over the ratios in
      increasing order, reaches ``quantile``: a conservative speed for ``quantile < 0.5``.

    Examples:
        >>> import torch
        >>> logits = torch.log(torch.tensor([[0.2, 0.3, 0.5]]))
        >>> ratios = torch.tensor([1.0, 2.0, 3.0])
        >>> [round(ratio_from_logits(logits, ratios, rule).item(), 4) for rule in RATIO_RULES]
        [3.0, 2.3, 2.0]
        >>> ratio_from_logits(logits, ratios, "quantile", quantile=0.2).item()
        1.0
    """
    if rule == "argmax":
        return ratios[logits.argmax(-1)].unsqueeze(-1)
    probabilities = logits.softmax(-1)
    if rule == "expected":
        return (probabilities * ratios).sum(-1, keepdim=True)
    if rule == "quantile":
        order = ratios.argsort()
        cumulative = probabilities.index_select(-1, order).cumsum(-1)
        # rounding may leave the total a hair below 1: the last ratio always qualifies
        cumulative[..., -1] = 1.0
        first = (cumulative < quantile - 1e-6).sum(-1, keepdim=True)
        return ratios[order][first]
    raise ValueError(f"rule must be one of {RATIO_RULES}, got {rule!r}.")


def exact_ratios(values: Sequence[float], device: torch.device | None = None) -> torch.Tensor:
    """The ratios ``values`` as the float32 tensor that every piece computes with, whatever
    the dtype of the module holding them (a cast of a module leaves its ratios alone)."""
    return torch.tensor(values, dtype=torch.float32, device=device)


def restore_ratios(ratios: torch.Tensor, values: Sequence[float]) -> torch.Tensor:
    """``ratios`` as a module's ``_apply`` left it, made anew from ``values`` where it no
    longer holds them (a cast, ``to_empty``); a move or ``share_memory`` keeps the tensor."""
    if ratios.dtype == torch.float32 and (
        ratios.is_meta or ratios.tolist() == exact_ratios(values).tolist()
    ):
        return ratios
    return exact_ratios(values, ratios.device)


def refuse_other_ratios(state_dict, key: str, values: Sequence[float], error_msgs: list) -> None:
    """For a module's ``_load_from_state_dict``: a state whose ratios at ``key`` are not the
    module's own ``values`` adds an error to ``error_msgs`` (``load_state_dict`` raises them
    together), rather than being loaded over them."""
    loaded = state_dict.get(key)
    if loaded is None or loaded.is_meta or loaded.tolist() == exact_ratios(values).tolist():
        return
    error_msgs.append(
        f"{key}: the state holds the ratios {loaded.tolist()} but the module was built with "
        f"{list(values)}: build it from the ratio set it was trained on (values and order)."
    )


class RatioClassifier(nn.Module):
    """An MLP from features ``[*B, F]`` to logits ``[*B, M]`` and a ratio ``[*B, 1]``.

    ``rule`` and ``quantile`` say how the ratio is read off the logits
    (:func:`ratio_from_logits`); they are execution settings, free to change after training.
    """

    def __init__(
        self,
        in_features: int,
        ratios: Sequence[float],
        *,
        num_cells: Sequence[int] = (128,),
        rule: str = "argmax",
        quantile: float = 0.5,
    ) -> None:
        super().__init__()
        ratios = check_ratios(ratios)
        self.mlp = MLP(
            in_features=in_features,
            out_features=len(ratios),
            num_cells=list(num_cells),
            activation_class=nn.ReLU,
        )
        self.ratio_values = tuple(ratios)
        self.register_buffer("ratios", exact_ratios(ratios))
        self.set_rule(rule, quantile)

    def _apply(self, fn, recurse=True):
        # a ratio is a value of the speed spec, not a weight: a cast (``.half()``,
        # ``.to(torch.bfloat16)``) would turn 0.8 into 0.7998
        super()._apply(fn, recurse)
        self.ratios = restore_ratios(self.ratios, self.ratio_values)
        return self

    def _load_from_state_dict(self, state_dict, prefix, *args) -> None:
        # the ratios are the module's own (its classes); args[-1] is torch's error_msgs
        refuse_other_ratios(state_dict, prefix + "ratios", self.ratio_values, args[-1])
        super()._load_from_state_dict(state_dict, prefix, *args)

    def set_rule(self, rule: str, quantile: float = 0.5) -> None:
        """Chooses how the executed ratio is read off the logits (checked here)."""
        if rule not in RATIO_RULES:
            raise ValueError(f"rule must be one of {RATIO_RULES}, got {rule!r}.")
        if not 0 < quantile <= 1:
            raise ValueError(f"quantile must lie in (0, 1], got {quantile}.")
        self.rule, self.quantile = rule, float(quantile)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self.mlp(features)
        ratio = ratio_from_logits(logits, self.ratios, self.rule, self.quantile)
        return logits, ratio


class RatioHead(TensorDictModule):
    r"""The ratio head of AutoSpeed as a TensorDictModule.

    A lightweight classifier over the ``M`` speed ratios of the training set,
    reading a chunk policy's latent features. :class:`~autospeed_rl.objectives.AutoSpeedLoss`
    trains it with cross-entropy towards the selected candidate ``m*``; at execution its
    ratio tells :class:`NonlinearTemporalAggregation` how fast the chunk runs: the arg-max
    class as in the paper, or the expectation or a quantile of the predicted distribution
    (``rule``, see :func:`ratio_from_logits`; :meth:`set_rule` changes it after training).

    Reads ``in_key`` ``[*B, F]``; writes ``logits_key`` ``[*B, M]`` and ``ratio_key``
    ``[*B, 1]`` (float32, whatever the features' dtype).

    Args:
        in_features: the feature size ``F``.
        ratios: the ``M`` speed ratios, in the candidates' order.

    Keyword Args:
        num_cells: hidden layer sizes. Defaults to ``(128,)``.
        rule: ``"argmax"`` (default), ``"expected"`` or ``"quantile"``.
        quantile: the quantile of ``rule="quantile"``. Defaults to 0.5.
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
        rule: str = "argmax",
        quantile: float = 0.5,
        in_key: NestedKey = FEATURES_KEY,
        logits_key: NestedKey = RATIO_LOGITS_KEY,
        ratio_key: NestedKey = RATIO_KEY,
    ) -> None:
        super().__init__(
            RatioClassifier(in_features, ratios, num_cells=num_cells, rule=rule, quantile=quantile),
            in_keys=[in_key],
            out_keys=[logits_key, ratio_key],
        )

    @property
    def ratios(self) -> torch.Tensor:
        return self.module.ratios

    def set_rule(self, rule: str, quantile: float = 0.5) -> None:
        """Chooses how the executed ratio is read off the logits (:func:`ratio_from_logits`)."""
        self.module.set_rule(rule, quantile)
