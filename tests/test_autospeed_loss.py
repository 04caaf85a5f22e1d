"""AutoSpeedLoss: selection, masking, vanilla equivalence, reductions, gradients, errors."""

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn

from autospeed_rl.modules import ChunkPolicy, RatioHead
from autospeed_rl.objectives import AutoSpeedLoss
from autospeed_rl.objectives.autospeed_loss import _selected
from autospeed_rl.transforms import SpeedCandidates

RATIOS = [0.8, 1.0, 1.5, 2.0]
H, D = 6, 3


class StubPolicy(TensorDictModuleBase):
    """Predicts a fixed chunk (plus a trainable offset, so gradients have somewhere to go)."""

    def __init__(self, chunk: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("chunk", chunk)
        self.offset = nn.Parameter(torch.zeros(()))
        self.in_keys = ["observation"]
        self.out_keys = [("vla_action", "chunk"), "features"]

    def forward(self, tensordict):
        tensordict.set(("vla_action", "chunk"), self.chunk + self.offset)
        tensordict.set("features", tensordict.get("observation"))
        return tensordict


def data(batch=(5,), seed=0):
    gen = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(*batch, 4, generator=gen),
            ("autospeed", "candidates"): torch.randn(*batch, len(RATIOS), H, D, generator=gen),
        },
        list(batch),
    )


def test_a_policy_that_outputs_one_candidate_selects_it_unless_infeasible():
    td = data()
    for target in range(len(RATIOS)):
        policy = StubPolicy(td["autospeed", "candidates"][:, target].clone())
        loss_fn = AutoSpeedLoss(policy, ratios=RATIOS, horizon=H)
        out = loss_fn(td)
        assert out["selected_index"].tolist() == [target] * 5
        assert out["loss_policy"].item() == 0.0
        feasible = torch.ones(5, len(RATIOS), dtype=torch.bool)
        feasible[:, target] = False
        out = loss_fn(td.clone().set(("autospeed", "feasible"), feasible))
        assert (out["selected_index"] != target).all()
        # among the others it is the cheapest by brute force
        cost = out["cost"].clone()
        cost[:, target] = float("inf")
        assert out["selected_index"].tolist() == cost.argmin(-1).tolist()


def test_a_huge_value_on_a_padded_step_changes_nothing():
    td = data()
    pad = torch.zeros(5, len(RATIOS), H, dtype=torch.bool)
    pad[:, 2:, 4:] = True
    td["autospeed", "candidates_is_pad"] = pad
    loud = td.clone()
    loud["autospeed", "candidates"][pad] = 1e30
    policy = ChunkPolicy(4, D, H, hidden=16, feature_dim=16, trunk_cells=(16,))
    loss_fn = AutoSpeedLoss(policy, RatioHead(16, RATIOS), ratios=RATIOS, horizon=H)
    quiet, noisy = loss_fn(td), loss_fn(loud)
    for key in ("loss_policy", "loss_ratio", "candidate_errors", "cost", "selected_index"):
        torch.testing.assert_close(quiet[key], noisy[key])


def test_vanilla_is_plain_mse_behaviour_cloning():
    td = data()
    target = td["autospeed", "candidates"][:, 1:2]  # one candidate: the demonstration
    vanilla_td = td.clone().set(("autospeed", "candidates"), target)
    policy = ChunkPolicy(4, D, H, hidden=16, feature_dim=16, trunk_cells=(16,))
    loss = AutoSpeedLoss(policy, ratios=[1.0], horizon=H)(vanilla_td)["loss_policy"]
    reference = F.mse_loss(policy(td.clone())["vla_action", "chunk"], target[:, 0])
    torch.testing.assert_close(loss, reference)
    (grad_ours,) = torch.autograd.grad(loss, policy.head.mlp[-1].weight)
    (grad_ref,) = torch.autograd.grad(reference, policy.head.mlp[-1].weight)
    torch.testing.assert_close(grad_ours, grad_ref)


def test_reductions_and_multi_dim_batches():
    td = data(batch=(3, 4))
    policy = ChunkPolicy(4, D, H, hidden=16, feature_dim=16, trunk_cells=(16,))
    head = RatioHead(16, RATIOS)
    outs = {
        r: AutoSpeedLoss(policy, head, ratios=RATIOS, horizon=H, reduction=r)(td)
        for r in ("none", "mean", "sum")
    }
    none = outs["none"]
    assert none["loss_policy"].shape == (3, 4) and none["loss_ratio"].shape == (3, 4)
    assert none["selected_index"].shape == (3, 4) and none["selected_index"].dtype == torch.long
    assert none["candidate_errors"].shape == (3, 4, len(RATIOS))
    for key in ("loss_policy", "loss_ratio"):
        torch.testing.assert_close(outs["mean"][key], none[key].mean())
        torch.testing.assert_close(outs["sum"][key], none[key].sum())
    # the selected loss is the selected candidate's error, element by element
    picked = none["candidate_errors"].gather(-1, none["selected_index"][..., None])[..., 0]
    torch.testing.assert_close(none["loss_policy"].detach(), picked)
    expected_ratio = torch.tensor(RATIOS)[none["selected_index"]]
    torch.testing.assert_close(none["selected_ratio"], expected_ratio)
    histogram = torch.bincount(none["selected_index"].flatten(), minlength=len(RATIOS)) / 12
    torch.testing.assert_close(outs["mean"]["selection_histogram"], histogram)
    torch.testing.assert_close(outs["mean"]["selected_ratio_mean"], expected_ratio.mean())
    # cross-entropy by hand
    logits = head(policy(td.clone()))["autospeed", "ratio_logits"]
    ce = -logits.log_softmax(-1).gather(-1, none["selected_index"][..., None])[..., 0]
    torch.testing.assert_close(none["loss_ratio"], ce)


def test_gradients_reach_policy_and_ratio_head_and_input_is_unchanged():
    td = data()
    before = td.clone()
    policy = ChunkPolicy(4, D, H, hidden=16, feature_dim=16, trunk_cells=(16,))
    head = RatioHead(16, RATIOS)
    loss_fn = AutoSpeedLoss(policy, head, ratios=RATIOS, horizon=H, ratio_coef=0.5)
    out = loss_fn(td)
    (out["loss_policy"] + out["loss_ratio"]).backward()
    for name, param in [*policy.named_parameters(), *head.named_parameters()]:
        assert param.grad is not None and param.grad.abs().sum() > 0, name
    assert not out["candidate_errors"].requires_grad and not out["cost"].requires_grad
    assert set(td.keys(True)) == set(before.keys(True))
    assert (td == before).all()
    assert [k for k in out.keys() if k.startswith("loss_")] == ["loss_policy", "loss_ratio"]


def test_set_keys_renames_what_the_loss_reads():
    td = data()
    td.rename_key_(("autospeed", "candidates"), "targets")
    policy = ChunkPolicy(4, D, H, hidden=16, feature_dim=16, trunk_cells=(16,))
    loss_fn = AutoSpeedLoss(policy, ratios=RATIOS, horizon=H)
    with pytest.raises(KeyError, match="candidates"):
        loss_fn(td)
    loss_fn.set_keys(candidates="targets")
    assert "targets" in loss_fn.in_keys
    assert loss_fn(td)["loss_policy"].shape == ()


def test_bad_inputs_are_named():
    policy = ChunkPolicy(4, D, H, hidden=16, feature_dim=16, trunk_cells=(16,))
    loss_fn = AutoSpeedLoss(policy, ratios=RATIOS, horizon=H)
    td = data()
    with pytest.raises(ValueError, match=r"M=4.*got \(5, 3, 6, 3\)"):
        loss_fn(td.clone().set(("autospeed", "candidates"), torch.randn(5, 3, H, D)))
    with pytest.raises(ValueError, match="horizon 5"):
        loss_fn(td.clone().set(("autospeed", "candidates"), torch.randn(5, 4, 5, D)))
    with pytest.raises(ValueError, match=r"\(5, 6, 3\) but the candidates .* \(5, 4, 6, 2\)"):
        loss_fn(td.clone().set(("autospeed", "candidates"), torch.randn(5, 4, H, 2)))
    with pytest.raises(KeyError, match="observation"):
        loss_fn(td.clone().exclude("observation"))
    with pytest.raises(ValueError, match="candidates_is_pad"):
        loss_fn(td.clone().set(("autospeed", "candidates_is_pad"), torch.zeros(5, 4)))
    with pytest.raises(ValueError, match="feasible"):
        loss_fn(td.clone().set(("autospeed", "feasible"), torch.ones(5, 3, dtype=torch.bool)))
    bad = td.clone()
    bad["autospeed", "candidates"][2, 1, 3, 0] = float("nan")
    with pytest.raises(ValueError, match=r"candidates.*nan at index \(2, 1, 3, 0\)"):
        loss_fn(bad)
    with pytest.raises(ValueError, match="must be > 0"):
        AutoSpeedLoss(policy, ratios=[0.5, 1.0], horizon=1)
    with pytest.raises(ValueError, match="error_space"):
        AutoSpeedLoss(policy, ratios=RATIOS, horizon=H, error_space="speed")
    with pytest.raises(ValueError, match="reduction"):
        AutoSpeedLoss(policy, ratios=RATIOS, horizon=H, reduction="avg")


def region_batch(transform: SpeedCandidates, n: int, region: str | None = None) -> TensorDict:
    """Region A (x < 0): a smooth future, predictable from the observation far ahead.
    Region B (x > 0): the same, but from step 3 on it is buried in fresh noise."""
    obs = torch.rand(n, 2) * 2 - 1
    if region is not None:
        obs[:, 0] = obs[:, 0].abs() * (1.0 if region == "B" else -1.0)
    t = torch.arange(transform.window_length).float()
    window = torch.stack(
        [torch.sin(2 * obs[:, :1] + 0.15 * t), torch.cos(2 * obs[:, 1:] + 0.1 * t)], dim=-1
    )
    noisy = (obs[:, 0] > 0)[:, None, None] & (t >= 3)[None, :, None]
    window = window + noisy * torch.randn_like(window)
    return transform(TensorDict({"observation": obs, ("vla_action", "chunk"): window}, [n]))


@pytest.mark.slow
def test_ratio_head_learns_fast_where_the_future_is_predictable_and_slow_where_not():
    torch.manual_seed(0)
    ratios, horizon = [0.5, 1.0, 2.0], 8
    transform = SpeedCandidates(ratios, horizon)
    policy = ChunkPolicy(2, 2, horizon, hidden=64, feature_dim=64, trunk_cells=(64,))
    head = RatioHead(64, ratios, num_cells=(64,))
    loss_fn = AutoSpeedLoss(policy, head, ratios=ratios, horizon=horizon)
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=1e-3)
    for _ in range(800):
        losses = loss_fn(region_batch(transform, 256))
        (losses["loss_policy"] + losses["loss_ratio"]).backward()
        optimizer.step()
        optimizer.zero_grad()
    with torch.no_grad():
        picked = {
            region: head(policy(region_batch(transform, 1000, region)))["autospeed", "ratio"]
            for region in "AB"
        }
    fast_in_a = (picked["A"] == 2.0).float().mean().item()
    slow_in_b = (picked["B"] == 0.5).float().mean().item()
    print(f"ratio head: r=2.0 in A {fast_in_a:.3f}, r=0.5 in B {slow_in_b:.3f}")
    assert fast_in_a > 0.8 and slow_in_b > 0.8


@pytest.mark.parametrize("space", ["action", "unit", "path"])
def test_the_error_space_selects_and_the_policy_trains_on_plain_mse(space):
    td = data(batch=(16,), seed=3)
    gen = torch.Generator().manual_seed(4)
    prediction = torch.randn(16, H, D, generator=gen)
    pad = torch.zeros(16, len(RATIOS), H, dtype=torch.bool)
    pad[:4, :, H - 2 :] = True
    td.set(("autospeed", "candidates_is_pad"), pad)
    loss_fn = AutoSpeedLoss(
        StubPolicy(prediction), ratios=RATIOS, horizon=H, error_space=space, delta_dims=[0, 1]
    )
    out = loss_fn(td)
    candidates = td["autospeed", "candidates"]
    for b in range(16):
        costs, plain = [], []
        for m, r in enumerate(RATIOS):
            valid = ~pad[b, m]
            error = prediction[b] - candidates[b, m]
            if space == "unit":
                error = error * torch.tensor([1 / r, 1 / r, 1.0])
            elif space == "path":  # positions of the delta dims, over the valid prefix
                error = torch.cat([error[:, :2].cumsum(0), error[:, 2:]], dim=-1)
            costs.append(error[valid].pow(2).mean().item() / torch.log(torch.tensor(H * r)))
            plain.append((prediction[b] - candidates[b, m])[valid].pow(2).mean().item())
        chosen = int(torch.tensor(costs).argmin())
        assert out["selected_index"][b].item() == chosen
        out_b = AutoSpeedLoss(
            StubPolicy(prediction[b : b + 1]),
            ratios=RATIOS,
            horizon=H,
            error_space=space,
            delta_dims=[0, 1],
            reduction="none",
        )(td[b : b + 1])
        assert out_b["loss_policy"].item() == pytest.approx(plain[chosen], rel=1e-5)


def test_a_detached_ratio_head_trains_itself_and_leaves_the_policy_alone():
    td = data(batch=(8,), seed=5)
    policy = ChunkPolicy(obs_dim=4, action_dim=D, horizon=H)

    def gradients(**kwargs):
        loss_fn = AutoSpeedLoss(
            policy, RatioHead(policy.feature_dim, RATIOS), ratios=RATIOS, horizon=H, **kwargs
        )
        loss_fn.zero_grad()
        loss_fn(td)["loss_ratio"].backward()
        policy_grad = [p.grad for p in loss_fn.policy_params.values(True, True)]
        head_grad = [p.grad for p in loss_fn.ratio_head_params.values(True, True)]
        return policy_grad, head_grad

    policy_grad, head_grad = gradients(ratio_detach=True)
    assert all(g is None or (g == 0).all() for g in policy_grad)
    assert any(g is not None and g.abs().sum() > 0 for g in head_grad)
    policy_grad, _ = gradients()  # attached: the classifier's loss reaches the features
    assert any(g is not None and g.abs().sum() > 0 for g in policy_grad)
    with pytest.raises(ValueError, match="ratio_detach"):
        AutoSpeedLoss(policy, ratios=RATIOS, horizon=H, ratio_detach="yes")


def test_the_candidates_and_the_ratio_head_must_share_the_loss_ratio_set():
    window = torch.randn(5, SpeedCandidates(RATIOS, H).window_length, D)
    td = SpeedCandidates(RATIOS, H)(TensorDict({"vla_action": {"chunk": window}}, [5]))
    torch.testing.assert_close(td["autospeed", "candidate_ratios"], torch.tensor([RATIOS] * 5))
    td["observation"] = torch.randn(5, 4)
    policy = StubPolicy(torch.zeros(5, H, D))
    AutoSpeedLoss(policy, RatioHead(4, RATIOS), ratios=RATIOS, horizon=H)(td)  # one set: fine

    # the same set in another order: the candidates' index m would mean another ratio
    shuffled = [RATIOS[i] for i in (1, 0, 3, 2)]
    with pytest.raises(ValueError, match=r"made at the ratios \[1.0, 0.8, 2.0, 1.5\]"):
        AutoSpeedLoss(policy, ratios=RATIOS, horizon=H)(
            SpeedCandidates(shuffled, H)(td.exclude("autospeed"))
        )
    with pytest.raises(ValueError, match=r"ratio head classifies over the ratios \[1.0, 0.8"):
        AutoSpeedLoss(policy, RatioHead(4, shuffled), ratios=RATIOS, horizon=H)
    with pytest.raises(ValueError, match="candidate_ratios.*must be shaped"):
        AutoSpeedLoss(policy, ratios=RATIOS, horizon=H)(
            td.clone().set(("autospeed", "candidate_ratios"), torch.ones(5, 1).expand(5, 1))
        )


class ScoredPolicy(TensorDictModuleBase):
    """A policy that scores its own candidates: prescribed errors, times a trainable scale."""

    def __init__(self, errors: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("prescribed", errors)
        self.scale = nn.Parameter(torch.ones(()))
        self.in_keys = ["observation"]
        self.out_keys = ["features"]
        self.calls = []

    def forward(self, tensordict):
        raise AssertionError("the loss must ask for the scorer, not run forward")

    def candidate_scorer(self, tensordict, *, error_space, delta_dims):
        self.calls.append((error_space, delta_dims))
        tensordict.set("features", tensordict.get("observation"))
        policy = self

        class Scorer:
            def errors(self, candidates, pad, ratios):
                return policy.scale * policy.prescribed

            def loss(self, target, pad, ratio):
                # the target's own mean, so the test can tell which candidate was passed
                return policy.scale * target.mean(dim=(-2, -1)) + ratio

        return Scorer()


def test_a_policy_that_scores_its_own_candidates_is_selected_on_its_errors():
    td = data()
    errors = torch.rand(5, len(RATIOS)) + 0.1
    policy = ScoredPolicy(errors)
    loss_fn = AutoSpeedLoss(
        policy, ratios=RATIOS, horizon=H, w=0.5, delta_dims=[0], error_space="unit"
    )
    out = loss_fn(td)
    assert policy.calls == [("unit", [0])]
    # an independent composite cost and argmin
    denominators = torch.tensor([0.5 + torch.log(torch.tensor(H * r)).item() for r in RATIOS])
    expected = (errors / denominators).argmin(-1)
    assert out["selected_index"].tolist() == expected.tolist()
    torch.testing.assert_close(out["candidate_errors"], errors)
    chosen = td["autospeed", "candidates"][torch.arange(5), expected]
    ratio = torch.tensor(RATIOS)[expected]
    torch.testing.assert_close(out["loss_policy"], (chosen.mean(dim=(-2, -1)) + ratio).mean())
    out["loss_policy"].backward()
    assert policy.scale.grad is not None
    # the "average" stage trains on the scorer's errors, with their gradient
    loss_fn.stage = "average"
    torch.testing.assert_close(loss_fn(td)["loss_policy"], errors.mean(-1).mean())


@pytest.mark.parametrize("batch", [(), (5,), (3, 4)])
def test_the_selected_candidate_is_take_along_dims(batch):
    gen = torch.Generator().manual_seed(0)
    candidates = torch.randn(*batch, 6, H, D, generator=gen)
    pad = torch.rand(*batch, 6, H, generator=gen) < 0.3
    index = torch.randint(0, 6, batch, generator=gen)
    expected = candidates.take_along_dim(index[..., None, None, None], dim=-3).squeeze(-3)
    assert torch.equal(_selected(candidates, index), expected)
    expected_pad = pad.take_along_dim(index[..., None, None], dim=-2).squeeze(-2)
    assert torch.equal(_selected(pad, index), expected_pad)
