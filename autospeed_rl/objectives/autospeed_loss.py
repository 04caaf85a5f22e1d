"""AutoSpeedLoss: train a chunk policy on the cheapest of M retimed targets, and its ratio head."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torchrl.data.vla import ACTION_CHUNK_KEY
from torchrl.objectives.common import LossModule

from autospeed_rl._masks import read_mask
from autospeed_rl.errors import ERROR_SPACES, CandidateScorer, RegressionScorer
from autospeed_rl.keys import (
    CANDIDATE_RATIOS_KEY,
    CANDIDATES_IS_PAD_KEY,
    CANDIDATES_KEY,
    FEASIBLE_KEY,
    RATIO_LOGITS_KEY,
)
from autospeed_rl.modules.ratio_head import (
    RatioClassifier,
    exact_ratios,
    refuse_other_ratios,
    restore_ratios,
)
from autospeed_rl.objectives.score_cache import ScoreCache
from autospeed_rl.objectives.selection import composite_cost, select_candidates
from autospeed_rl.retiming import check_finite, check_ratios
from autospeed_rl.spec import SpeedSpec, check_cost_denominator

__all__ = ["STAGES", "AutoSpeedLoss"]

_REDUCTIONS = ("none", "mean", "sum")
#: The three-stage schedule of generative heads (regression heads stay in "select").
STAGES = ("average", "select", "follow")


class AutoSpeedLoss(LossModule):
    r"""AutoSpeed's multi-target selective loss for a chunk policy, with its ratio head.

    The replay buffer supplies ``M`` candidate targets per sample (the demonstrated
    future retimed at ratios ``r_1..r_M`` by :class:`~autospeed_rl.transforms.SpeedCandidates`).
    The policy scores them (see below); each candidate gets its error ``E_m`` (over valid
    steps only) and the composite cost

    .. math::

        J_m = \frac{E_m}{w + \log(H r_m)}, \qquad
        m^\star = \arg\min_{m \text{ feasible}} J_m,

    and the policy trains on candidate ``m*`` alone: ``loss_policy`` is the plain MSE to it
    over its valid steps (``E_{m*}`` when ``error_space="action"``). The choice carries no
    gradient. The ratio head, when given, learns to predict ``m*`` from the
    policy's features: ``loss_ratio = ratio_coef * CE(logits, m*)``. With ``ratios=[1.0]``
    this is exactly MSE behaviour cloning on the demonstration: the vanilla baseline
    runs the same code path.

    Candidates with no valid step (only possible for delta dims at the very end of an
    episode) are treated as infeasible; a row with no feasible candidate trains on the
    ratio closest to 1.

    Scoring is the policy's: a policy with ``candidate_scorer(tensordict, error_space=,
    delta_dims=)`` runs what the candidates share once and returns a
    :class:`~autospeed_rl.errors.CandidateScorer`, whose ``errors`` give ``E_m`` and whose
    ``loss`` trains on the selected candidate; any other TensorDictModule that writes a
    chunk is scored as a regression policy (:class:`~autospeed_rl.errors.RegressionScorer`).
    The library's policies:

    - regression (:class:`~autospeed_rl.modules.ChunkPolicy` with its MLP head): its chunk
      against every candidate in ``error_space``
      (:func:`~autospeed_rl.errors.chunk_errors`), the plain MSE on ``m*``;
    - generative (``head="diffusion"`` or ``"flow"``): the noise (or velocity) prediction
      error of each candidate in ``error_space``, every candidate under the same draw (the
      error spaces then rank candidates as they would the one-step clean estimates: see
      :mod:`~autospeed_rl.modules.generative_heads`); the encoder and trunk run once per
      sample and only the head on ``B x M``; the plain denoising loss on ``m*``;
    - ACT (:class:`~autospeed_rl.modules.ACTChunkPolicy`, a CVAE whose training pass needs
      the target): the chunk it executes against every candidate, ACT's L1 + beta KL of the
      posterior pass on ``m*``. A policy with ``averages_candidates = False`` (ACT) refuses
      the ``"average"`` stage.

    ``stage`` (an attribute that :class:`AutoSpeedSchedule` steps) follows the paper's
    recipe for generative heads: ``"average"`` trains on the mean error (in ``error_space``)
    over the feasible candidates; ``"select"`` on ``m*`` (regression heads use it
    throughout); ``"follow"`` freezes the ratio head (no gradient, no ``loss_ratio``) and
    trains on the feasible candidate it ranks highest. The ratio head learns ``m*`` in the
    other two stages.

    Reads: the policy's ``in_keys`` (``"observation"``, ...), ``candidates``
    ``[*B, M, H, D]``, and optionally ``candidates_is_pad`` ``[*B, M, H]``,
    ``feasible`` ``[*B, M]`` (absent: all valid / all feasible) and ``candidate_ratios``
    ``[*B, M]`` (the ratios the candidates were made at: any difference from the loss's
    own, in value or order, is an error). The candidates must be
    finite everywhere, padding included (SpeedCandidates fills it); what finite values
    padded steps hold never matters. The input tensordict is left unchanged.

    Writes (``reduction="mean"`` or ``"sum"``: scalars; ``"none"``: ``[*B]``):
    ``loss_policy`` and, with a ratio head, ``loss_ratio``. Diagnostics, detached and
    without the ``loss_`` prefix (trainers sum every ``loss_*`` entry):
    ``selected_index`` ``[*B]`` long, ``selected_ratio`` ``[*B]``, ``candidate_errors``
    ``[*B, M]``, ``cost`` ``[*B, M]``, ``selected_ratio_mean`` scalar,
    ``selection_histogram`` ``[M]`` (the fraction of samples that selected each ratio),
    ``no_feasible_fraction`` scalar (the samples with no feasible candidate, trained on the
    ratio closest to 1) and, with a ratio head, ``ratio_accuracy`` (how often its arg-max
    is ``m*``). As torchrl's losses, it also takes its inputs as keyword tensors, a nested
    key's parts joined by ``_`` (``loss(observation=o, autospeed_candidates=c)``), and then
    returns the ``out_keys``' values as a tuple.

    The ratios are values of the speed spec, not weights: they stay float32 and exact
    (``selected_ratio`` too) whatever ``.to()``, ``.half()`` or ``.double()`` does to the
    loss's parameters.

    Args:
        policy: a TensorDictModule writing the predicted chunk ``[*B, H, D]`` at
            ``action_chunk`` (and the features its ratio head reads), e.g.
            :class:`~autospeed_rl.modules.ChunkPolicy`.
        ratio_head: a TensorDictModule reading the policy's output and writing
            ``ratio_logits`` ``[*B, M]``, e.g. :class:`~autospeed_rl.modules.RatioHead`.

    Keyword Args:
        ratios: the ``M`` ratios, in the candidates' order.
        horizon: ``H``.
        w: the style constant of the cost (smaller: more aggressive). ``w + log(H r_min)``
            must be > 0.
        ratio_coef: weight of ``loss_ratio``. Its gradient reaches the policy's features: a
            cross-entropy of order 1 beside a policy MSE orders of magnitude smaller (small
            action units) then shapes the features for the classifier rather than for the
            chunk; scale it down, or set ``ratio_detach``.
        ratio_detach: the ratio head reads the policy's features without passing gradient
            back (a probe): ``loss_ratio`` then trains the head alone, whatever its scale.
        error_space: ``"action"`` (the paper's raw MSE), ``"unit"`` or ``"path"``: how delta
            dims are compared when selecting, see :func:`~autospeed_rl.errors.chunk_errors`
            (for a generative head: its noise or velocity errors). In the select and follow
            stages the policy then trains on the selected candidate's plain MSE (or
            denoising loss) whatever the space (so ``ratios=[1.0]`` is plain behaviour
            cloning in every space); the average stage trains on the errors in the space. ``"path"``
            compares the positions a delta arm reaches, as the paper's MSE compares the
            absolute positions of a joint-position arm.
        delta_dims: indices of the delta action dims.
        reduction: ``"none"`` | ``"mean"`` | ``"sum"`` over the batch; None is ``"mean"``,
            as in torchrl's losses.
        stage: ``"average"`` | ``"select"`` | ``"follow"``. Defaults to ``"select"``.
        score_cache: a :class:`~autospeed_rl.objectives.ScoreCache` of the replay buffer's
            rows: a sample's candidates are scored only when its row's stored errors are
            stale, and selected from the stored ones otherwise (the average stage, which
            scores every candidate anyway, fills it). Reads the sample's ``row`` key and
            writes ``scored_fraction`` (of this batch), ``stale_agreed`` and
            ``stale_compared`` (over the run: re-scored rows whose stored errors selected
            the candidate their new ones select). None (default): every sample is scored
            at every step, the paper's.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from autospeed_rl.modules import ChunkPolicy, RatioHead
        >>> ratios = [0.8, 1.0, 1.5]
        >>> policy = ChunkPolicy(obs_dim=6, action_dim=2, horizon=4)
        >>> loss_fn = AutoSpeedLoss(
        ...     policy, RatioHead(policy.feature_dim, ratios), ratios=ratios, horizon=4
        ... )
        >>> candidates = torch.randn(5, 3, 4, 2)  # [B, M, H, D], e.g. from SpeedCandidates
        >>> td = TensorDict(
        ...     {"observation": torch.randn(5, 6), ("autospeed", "candidates"): candidates}, [5]
        ... )
        >>> losses = loss_fn(td)
        >>> (losses["loss_policy"] + losses["loss_ratio"]).backward()
        >>> losses["selected_index"].shape, losses["selection_histogram"].shape
        (torch.Size([5]), torch.Size([3]))
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys of :class:`AutoSpeedLoss`.

        Attributes:
            candidates (NestedKey): the M targets ``[*B, M, H, D]``.
                Default ``("autospeed", "candidates")``.
            candidates_is_pad (NestedKey): their pad mask ``[*B, M, H]``.
                Default ``("autospeed", "candidates_is_pad")``.
            feasible (NestedKey): their feasibility ``[*B, M]``.
                Default ``("autospeed", "feasible")``.
            action_chunk (NestedKey): the chunk the policy predicts ``[*B, H, D]``.
                Default ``("vla_action", "chunk")``.
            ratio_logits (NestedKey): what the ratio head writes ``[*B, M]``.
                Default ``("autospeed", "ratio_logits")``.
            candidate_ratios (NestedKey): the ratio of each candidate ``[*B, M]``, as
                SpeedCandidates writes it; checked against the loss's ratios when present.
                Default ``("autospeed", "candidate_ratios")``.
            row (NestedKey): each sample's row in the replay buffer ``[*B]`` (what a
                torchrl replay buffer's sample holds); read with a ``score_cache`` only.
                Default ``"index"``.
        """

        candidates: NestedKey = CANDIDATES_KEY
        candidates_is_pad: NestedKey = CANDIDATES_IS_PAD_KEY
        feasible: NestedKey = FEASIBLE_KEY
        action_chunk: NestedKey = ACTION_CHUNK_KEY
        ratio_logits: NestedKey = RATIO_LOGITS_KEY
        candidate_ratios: NestedKey = CANDIDATE_RATIOS_KEY
        row: NestedKey = "index"

    default_keys = _AcceptedKeys

    policy: TensorDictModuleBase
    policy_params: TensorDictParams
    target_policy_params: TensorDictParams
    ratio_head: TensorDictModuleBase | None
    ratio_head_params: TensorDictParams | None
    target_ratio_head_params: TensorDictParams | None

    def __init__(
        self,
        policy: TensorDictModuleBase,
        ratio_head: TensorDictModuleBase | None = None,
        *,
        ratios: Sequence[float] | torch.Tensor,
        horizon: int,
        w: float = 0.0,
        ratio_coef: float = 1.0,
        ratio_detach: bool = False,
        error_space: str = "action",
        delta_dims: Sequence[int] | None = None,
        reduction: str | None = "mean",
        stage: str = "select",
        score_cache: ScoreCache | None = None,
    ) -> None:
        self._in_keys = None
        self._out_keys = None
        super().__init__()
        ratio_values = check_ratios(ratios)
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon}.")
        check_cost_denominator(ratio_values, horizon, w)
        if error_space not in ERROR_SPACES:
            raise ValueError(f"error_space must be one of {ERROR_SPACES}, got {error_space!r}.")
        reduction = "mean" if reduction is None else reduction  # as torchrl's losses read None
        if reduction not in _REDUCTIONS:
            raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}.")
        self._averages = bool(getattr(policy, "averages_candidates", True))
        self._ratio_values = ratio_values
        self.register_buffer("ratios", exact_ratios(ratio_values))
        self.horizon = int(horizon)
        self.w = float(w)
        self.ratio_coef = float(ratio_coef)
        if not isinstance(ratio_detach, bool):
            raise ValueError(f"ratio_detach must be True or False, got {ratio_detach!r}.")
        self.ratio_detach = ratio_detach
        self.error_space = error_space
        self.delta_dims = None if delta_dims is None else [int(d) for d in delta_dims]
        self.reduction = reduction
        self.convert_to_functional(policy, "policy")
        head_ratios = getattr(ratio_head, "ratios", None)
        if torch.is_tensor(head_ratios) and head_ratios.tolist() != self.ratios.tolist():
            raise ValueError(
                f"the ratio head classifies over the ratios {_listed(head_ratios)} but the loss "
                f"was built with {list(ratio_values)}: build both from one ratio set (values "
                "and order)."
            )
        if ratio_head is not None:
            self.convert_to_functional(ratio_head, "ratio_head")
        else:
            self.ratio_head = None
        if score_cache is not None and score_cache.errors.shape[1] != len(ratio_values):
            raise ValueError(
                f"the score cache holds {score_cache.errors.shape[1]} candidates per row but "
                f"the loss has {len(ratio_values)} ratios."
            )
        self.score_cache = score_cache
        self.stage = stage

    @classmethod
    def from_spec(
        cls,
        policy: TensorDictModuleBase,
        ratio_head: TensorDictModuleBase | None,
        spec: SpeedSpec,
        **kwargs,
    ) -> AutoSpeedLoss:
        """The loss of a :class:`~autospeed_rl.spec.SpeedSpec`: its ratios, horizon, ``w``
        and delta dims; ``kwargs`` are the other keyword arguments."""
        return cls(
            policy,
            ratio_head,
            ratios=spec.ratios,
            horizon=spec.horizon,
            w=spec.w,
            delta_dims=spec.delta_dims,
            **kwargs,
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None  # rebuilt from the renamed keys on next access

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            keys = self.tensor_keys
            self._in_keys = [
                *self.policy.in_keys,
                keys.candidates,
                keys.candidates_is_pad,
                keys.feasible,
                keys.candidate_ratios,
                *([keys.row] if self.score_cache is not None else []),
            ]
        return self._in_keys

    @in_keys.setter
    def in_keys(self, value) -> None:
        self._in_keys = value

    @property
    def out_keys(self) -> list[str]:
        if self._out_keys is None:
            self._out_keys = self._stage_out_keys(getattr(self, "_stage", None))
        return self._out_keys

    def _stage_out_keys(self, stage: str | None) -> list[str]:
        """What forward writes in ``stage`` (the follow stage freezes the ratio head: no
        ``loss_ratio``)."""
        ratio = []
        if self.ratio_head is not None:
            ratio = ["ratio_accuracy"] if stage == "follow" else ["loss_ratio", "ratio_accuracy"]
        if self.score_cache is not None:
            ratio += ["scored_fraction", "stale_agreed", "stale_compared"]
        return [
            "loss_policy",
            *ratio,
            "selected_index",
            "selected_ratio",
            "candidate_errors",
            "cost",
            "selected_ratio_mean",
            "no_feasible_fraction",
            "selection_histogram",
        ]

    @out_keys.setter
    def out_keys(self, value) -> None:
        self._out_keys = value

    @property
    def stage(self) -> str:
        """The training stage: ``"average"``, ``"select"`` or ``"follow"`` (see the class doc)."""
        return self._stage

    @stage.setter
    def stage(self, value: str) -> None:
        if value not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {value!r}.")
        if value == "average" and not self._averages:
            raise ValueError(
                'stage "average" trains on every candidate\'s error; a conditional policy '
                'trains on one target at a time: use "select" or "follow".'
            )
        if value == "follow" and self.ratio_head is None:
            raise ValueError(
                'stage "follow" trains on the ratio head\'s pick: it needs a ratio head.'
            )
        previous = getattr(self, "_stage", None)
        self._stage = value
        if value != previous and self._out_keys == self._stage_out_keys(previous):
            self._out_keys = None  # what forward writes follows the stage (not a selection)

    def _apply(self, fn, recurse=True):
        # the ratios are values of the speed spec, not weights: a cast of the loss leaves
        # them exact (see RatioClassifier), here and in a RatioClassifier's copy in the ratio
        # head's parameters (a head of another class keeps what its own buffers became; the
        # loss reads only its logits). LossModule._apply takes no ``recurse``: it always does
        super()._apply(fn)
        self.ratios = restore_ratios(self.ratios, self._ratio_values)
        if self.ratio_head is not None:
            for name, module in self.ratio_head.named_modules():
                if isinstance(module, RatioClassifier):
                    key = (*name.split("."), "ratios") if name else ("ratios",)
                    held = self.ratio_head_params.get(key)
                    self.ratio_head_params.set(key, restore_ratios(held, module.ratio_values))
        return self

    def _load_from_state_dict(self, state_dict, prefix, *args) -> None:
        refuse_other_ratios(state_dict, prefix + "ratios", self._ratio_values, args[-1])
        super()._load_from_state_dict(state_dict, prefix, *args)

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        candidates, pad, feasible = self._candidates(tensordict)
        if tensordict.batch_dims == 0 and candidates.dim() > 3:
            # keyword tensors (or an unbatched tensordict of a batch): the batch is the
            # candidates' leading dims, not whatever leading shape the inputs happen to share
            tensordict = tensordict.copy().auto_batch_size_(batch_dims=candidates.dim() - 3)
        if pad is not None:
            feasible = feasible & ~pad.all(dim=-1)
        policy_input = tensordict.select(*self.policy.in_keys, strict=False).copy()
        missing = [k for k in self.policy.in_keys if k not in policy_input.keys(True)]
        if missing:
            raise KeyError(f"{type(self).__name__}: the policy's input {missing} is missing.")

        cache = self.score_cache
        if cache is not None:
            rows = tensordict.get(self.tensor_keys.row, default=None)
            if rows is None:
                raise KeyError(
                    f"{type(self).__name__}: a score cache needs each sample's buffer row "
                    f"{self.tensor_keys.row!r} (a replay buffer's sample holds it)."
                )
            if tensordict.batch_dims != 1:
                raise ValueError(
                    f"{type(self).__name__}: a score cache reads samples batched along one dim "
                    f"[B] (a replay buffer's), got batch size {tuple(tensordict.batch_size)}."
                )
            cache.check_rows(rows)
            cache.tick()
            # the average stage scores every row (and stores them all)
            stale = cache.stale(rows) if self.stage != "average" else torch.ones_like(rows) > 0
        with self.policy_params.to_module(self.policy):
            scorer = self._scorer(policy_input)
            if self.stage == "average":
                errors = scorer.errors(candidates, pad, self.ratios)
                if cache is not None:
                    cache.store(rows, errors)
            elif cache is None:
                # Selection needs every candidate's error but the gradient only the selected
                # one's: scoring all M without autograd and training on m* alone keeps the
                # backward pass as cheap as with a single target.
                with torch.no_grad():
                    errors = scorer.errors(candidates, pad, self.ratios)
            else:
                with torch.no_grad():
                    errors = self._cached_errors(
                        tensordict, scorer, rows, stale, candidates, pad, feasible
                    )
            cost = composite_cost(errors.detach(), self._ratio_values, self.horizon, self.w)
            index = select_candidates(cost, feasible, ratios=self._ratio_values)
            logits = self._ratio_logits(policy_input, index.shape)
            if self.stage == "average":
                # the mean over feasible candidates (the selected one where none is)
                weights = torch.where(
                    feasible.any(-1, keepdim=True),
                    feasible.to(errors.dtype),
                    F.one_hot(index, feasible.shape[-1]).to(errors.dtype),
                )
                loss_policy = (errors * weights).sum(-1) / weights.sum(-1)
            else:
                if self.stage == "follow":  # the ratio head's most likely feasible candidate
                    picked = logits.detach().masked_fill(~feasible, -math.inf).argmax(-1)
                    index = torch.where(feasible.any(-1), picked, index)
                loss_policy = scorer.loss(
                    _selected(candidates, index),
                    None if pad is None else _selected(pad, index),
                    self.ratios[index],
                )

        num = len(self._ratio_values)
        selected_ratio = self.ratios[index]
        out = {
            "loss_policy": self._reduce(loss_policy),
            "selected_index": index,
            "selected_ratio": selected_ratio,
            "candidate_errors": errors.detach(),
            "cost": cost,
            "selected_ratio_mean": selected_ratio.mean(),
            # rows trained on the ratio closest to 1 because no candidate was feasible
            "no_feasible_fraction": (~feasible.any(-1)).to(selected_ratio.dtype).mean(),
            "selection_histogram": torch.bincount(index.flatten(), minlength=num).to(
                selected_ratio.dtype
            )
            / max(index.numel(), 1),
        }
        if cache is not None:
            out["scored_fraction"] = stale.to(selected_ratio.dtype).mean()
            out["stale_agreed"] = cache.agreed.to(selected_ratio.dtype)
            out["stale_compared"] = cache.compared.to(selected_ratio.dtype)
        if logits is not None:
            out["ratio_accuracy"] = (logits.detach().argmax(-1) == index).float().mean()
            if self.stage != "follow":
                cross_entropy = F.cross_entropy(
                    logits.reshape(-1, logits.shape[-1]), index.reshape(-1), reduction="none"
                ).view(index.shape)  # reshape: an unbatched sample has no dim to flatten
                out["loss_ratio"] = self.ratio_coef * self._reduce(cross_entropy)
        return TensorDict(out, batch_size=[])

    def _cached_errors(
        self,
        tensordict: TensorDictBase,
        scorer: CandidateScorer,
        rows: torch.Tensor,
        stale: torch.Tensor,
        candidates: torch.Tensor,
        pad: torch.Tensor | None,
        feasible: torch.Tensor,
    ) -> torch.Tensor:
        """``E_m`` ``[B, M]`` with a score cache: the stale rows scored (by the batch's
        scorer when every row is stale, else by a scorer of those rows alone, under its own
        draw), the others read from the cache; each re-scored row's old selection is counted
        against its new one."""
        cache = self.score_cache
        errors = cache.errors[rows].to(candidates.dtype)
        if bool(stale.any()):
            if bool(stale.all()):
                fresh = scorer.errors(candidates, pad, self.ratios)
            else:
                inputs = tensordict[stale].select(*self.policy.in_keys, strict=False).copy()
                fresh = self._scorer(inputs).errors(
                    candidates[stale], None if pad is None else pad[stale], self.ratios
                )
            again = cache.scored(rows[stale])
            if bool(again.any()):
                before, after = (
                    select_candidates(
                        composite_cost(e, self._ratio_values, self.horizon, self.w),
                        feasible[stale][again],
                        ratios=self._ratio_values,
                    )
                    for e in (errors[stale][again], fresh[again])  # the stored, the new
                )
                cache.count((before == after).sum(), again.sum())
            cache.store(rows[stale], fresh)
            errors[stale] = fresh  # each sample its own (a row drawn twice keeps one of them)
        return errors

    def _scorer(self, policy_input: TensorDictBase) -> CandidateScorer:
        """The policy's scorer of this batch (its ``candidate_scorer``), or, for any other
        TensorDictModule writing a chunk, a :class:`~autospeed_rl.errors.RegressionScorer` of
        that chunk. Either way the policy's features end up in ``policy_input`` for the ratio
        head."""
        make = getattr(self.policy, "candidate_scorer", None)
        if make is not None:
            return make(policy_input, error_space=self.error_space, delta_dims=self.delta_dims)
        chunk_key = self.tensor_keys.action_chunk
        chunk = self.policy(policy_input).get(chunk_key, default=None)
        if chunk is None:
            raise KeyError(
                f"{type(self).__name__}: the policy wrote no chunk at {chunk_key!r} (it wrote "
                f"{sorted(map(str, policy_input.keys(True, True)))}): set "
                "loss.set_keys(action_chunk=...) to the key it writes."
            )
        return RegressionScorer(
            chunk,
            error_space=self.error_space,
            delta_dims=self.delta_dims,
            chunk_key=chunk_key,
        )

    def _ratio_logits(
        self, policy_output: TensorDictBase, batch: torch.Size
    ) -> torch.Tensor | None:
        """The ratio head's logits; frozen (no gradient) in the follow stage."""
        if self.ratio_head is None:
            return None
        if self.ratio_detach:
            policy_output = policy_output.detach()
        frozen = torch.no_grad() if self.stage == "follow" else contextlib.nullcontext()
        with self.ratio_head_params.to_module(self.ratio_head), frozen:
            logits = self.ratio_head(policy_output).get(self.tensor_keys.ratio_logits)
        num = len(self._ratio_values)
        if logits.shape != batch + (num,):
            raise ValueError(
                f"{type(self).__name__}: the ratio head's {self.tensor_keys.ratio_logits!r} "
                f"must be shaped {tuple(batch + (num,))}, got {tuple(logits.shape)}."
            )
        return logits

    def _candidates(
        self, tensordict: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """Reads and checks the candidates, their pad mask and their feasibility."""
        keys = self.tensor_keys
        candidates = tensordict.get(keys.candidates, default=None)
        if candidates is None:
            raise KeyError(
                f"{type(self).__name__}: the candidates {keys.candidates!r} are missing "
                "(build them with SpeedCandidates)."
            )
        num = len(self._ratio_values)
        if candidates.dim() < 3 or candidates.shape[-3] != num:
            raise ValueError(
                f"{type(self).__name__}: {keys.candidates!r} must be shaped [*B, M={num}, H, D] "
                f"for the {num} ratios {list(self._ratio_values)}, got {tuple(candidates.shape)}."
            )
        if candidates.shape[-2] != self.horizon:
            raise ValueError(
                f"{type(self).__name__}: {keys.candidates!r} has horizon {candidates.shape[-2]} "
                f"(shape {tuple(candidates.shape)}) but the loss was built with horizon "
                f"{self.horizon}."
            )
        owner, device = type(self).__name__, candidates.device
        # Absent, the pad mask stays None: the error pass then skips the masking.
        pad = None
        if keys.candidates_is_pad in tensordict.keys(True):
            shape = candidates.shape[:-1]
            pad = read_mask(tensordict, keys.candidates_is_pad, shape, fill=False, owner=owner)
        # Padding included: an inf there would give the error's square, masked out, a nan
        # gradient all the same (inf * 0).
        check_finite(candidates, repr(keys.candidates))
        feasible = read_mask(
            tensordict, keys.feasible, candidates.shape[:-2], fill=True, owner=owner, device=device
        )
        made_at = tensordict.get(keys.candidate_ratios, default=None)
        if made_at is not None:
            expected = candidates.shape[:-2]
            if made_at.shape != expected:
                raise ValueError(
                    f"{owner}: {keys.candidate_ratios!r} must be shaped {tuple(expected)}, got "
                    f"{tuple(made_at.shape)}."
                )
            mismatch = made_at.reshape(-1, num) != self.ratios.to(made_at)
            if mismatch.any():
                row = made_at.reshape(-1, num)[mismatch.any(-1)][0]
                raise ValueError(
                    f"{owner}: the candidates were made at the ratios {_listed(row)} "
                    f"({keys.candidate_ratios!r}) but the loss was built with "
                    f"{list(self._ratio_values)}: build SpeedCandidates and the loss from one "
                    "ratio set (values and order)."
                )
        return candidates, pad, feasible

    def _reduce(self, value: torch.Tensor) -> torch.Tensor:
        if self.reduction == "mean":
            return value.mean()
        if self.reduction == "sum":
            return value.sum()
        return value


def _selected(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Each sample's selected candidate: ``values[..., index, ...]`` for ``values``
    ``[*B, M, ...]`` and ``index`` ``[*B]`` in ``[0, M)`` (what :func:`select_candidates`
    returns), as ``[*B, ...]``: one ``index_select`` over the flattened ``B x M`` rows,
    where ``take_along_dim`` would broadcast the index over every trailing dim."""
    batch, num = index.shape, values.shape[index.dim()]
    flat = values.reshape(-1, *values.shape[index.dim() + 1 :])
    rows = torch.arange(index.numel(), device=index.device) * num + index.reshape(-1)
    return flat.index_select(0, rows).reshape(*batch, *flat.shape[1:])


def _listed(ratios: torch.Tensor) -> list[float]:
    """Ratios as a message prints them (float32 rounding left out)."""
    return [round(r, 6) for r in ratios.tolist()]
