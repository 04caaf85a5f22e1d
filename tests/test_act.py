"""ACT as an AutoSpeed chunk policy: prior-pass selection, ACT's loss on the chosen candidate."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.objectives import ACTLoss

from autospeed_rl.modules import ACTChunkPolicy, RatioHead
from autospeed_rl.objectives import AutoSpeedLoss

OBS, ACTION, H = 10, 3, 8
RATIOS = [0.8, 1.0, 1.5, 2.0]
SMALL = dict(hidden_dim=32, nheads=2, num_encoder_layers=1, num_decoder_layers=2, dropout=0.0)


def make_policy(**kwargs):
    torch.manual_seed(0)
    return ACTChunkPolicy(OBS, ACTION, H, **{**SMALL, **kwargs})


def batch(b=16, seed=1):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(b, OBS, generator=g),
            ("autospeed", "candidates"): torch.randn(b, len(RATIOS), H, ACTION, generator=g),
            ("autospeed", "candidates_is_pad"): torch.rand(b, len(RATIOS), H, generator=g) > 0.8,
        },
        [b],
    )


def test_prior_chunk_and_decoder_features():
    loc, scale = torch.randn(OBS), torch.rand(OBS) + 0.5
    policy = make_policy(obs_loc=loc, obs_scale=scale).eval()
    observation = torch.randn(5, OBS)
    out = policy(TensorDict({"observation": observation}, [5]))
    model, x = policy.model, (observation - loc) / scale
    expected, mu, _ = model(x)
    torch.testing.assert_close(out["vla_action", "chunk"], expected)
    assert mu.eq(0).all()
    # the decoder's tokens, recomputed from ACTModel's modules with z = 0
    memory = torch.stack([model.obs_proj(x), model.latent_out_proj(torch.zeros(5, 32))], 1)
    queries = model.action_queries.weight.expand(5, -1, -1)
    tokens = model.transformer_decoder(queries, memory)
    torch.testing.assert_close(out["features"], tokens.mean(1))
    torch.testing.assert_close(model.action_head(tokens), expected)
    # the hook that caught the tokens lives for one pass: no state, no graph held after it
    assert not model.transformer_decoder._forward_hooks
    assert not any(torch.is_tensor(v) for v in vars(policy).values())


def test_conditional_loss_is_torchrl_act_loss():
    policy = make_policy(kl_weight=10.0)
    observation, target = torch.randn(6, OBS), torch.randn(6, H, ACTION)
    td = TensorDict({"observation": observation}, [6])
    torch.manual_seed(5)  # the same reparameterisation draw for both
    ours = policy.conditional_loss(td, target, None)
    actor = TensorDictModule(
        policy.model,
        in_keys=["observation", "action_chunk"],
        out_keys=["action_pred", "mu", "log_var"],
    )
    reference = ACTLoss(actor, kl_weight=10.0, reduction="none")
    torch.manual_seed(5)
    theirs = reference(
        TensorDict({"observation": observation, ("vla_action", "chunk"): target}, [6])
    )
    torch.testing.assert_close(ours, theirs["loss_act"])
    # padded steps do not count: equal to the L1 over the valid steps alone
    pad = torch.zeros(6, H, dtype=torch.bool)
    pad[:, -3:] = True
    torch.manual_seed(5)
    masked = policy.conditional_loss(td, target, pad)
    torch.manual_seed(5)
    chunk, mu, log_var = policy.model(observation, target)
    l1 = (chunk - target)[:, :-3].abs().mean((-1, -2))
    kl = -0.5 * (1 + log_var - mu**2 - log_var.exp()).sum(-1)
    torch.testing.assert_close(masked, l1 + 10.0 * kl)


def test_autospeed_loss_selects_with_the_prior_and_trains_the_posterior():
    policy = make_policy()
    head = RatioHead(policy.feature_dim, RATIOS)
    loss_fn = AutoSpeedLoss(policy, head, ratios=RATIOS, horizon=H)
    td = batch()
    losses = loss_fn(td)
    for key in (
        "selected_index",
        "candidate_errors",
        "cost",
        "selection_histogram",
        "ratio_accuracy",
    ):
        assert key in losses.keys()
    # errors: the z = 0 chunk against each candidate, MSE over valid steps, a naive loop
    prior = policy(td.select("observation").clone())["vla_action", "chunk"].detach()
    candidates, pad = td["autospeed", "candidates"], td["autospeed", "candidates_is_pad"]
    for b in range(4):
        for m, r in enumerate(RATIOS):
            valid = ~pad[b, m]
            error = ((prior[b] - candidates[b, m]) ** 2)[valid].mean() if valid.any() else None
            if error is not None:
                got = losses["candidate_errors"][b, m]
                torch.testing.assert_close(got, error, rtol=1e-5, atol=1e-6)
                assert math.isclose(
                    losses["cost"][b, m].item(), error.item() / math.log(H * r), rel_tol=1e-5
                )
    (losses["loss_policy"] + losses["loss_ratio"]).backward()
    # ACT's loss reaches the CVAE encoder (posterior pass), the ratio loss the ratio head
    assert policy.model.cvae_encoder.layers[0].linear1.weight.grad.abs().sum() > 0
    for name, param in head.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name
    # the ratio loss alone reaches the decoder through the z = 0 features, not the encoder
    policy.zero_grad()
    loss_fn(td)["loss_ratio"].backward()
    assert policy.model.action_queries.weight.grad.abs().sum() > 0
    assert policy.model.cvae_encoder.layers[0].linear1.weight.grad is None


def test_act_under_autospeed_learns():
    policy = make_policy()
    loss_fn = AutoSpeedLoss(policy, RatioHead(policy.feature_dim, RATIOS), ratios=RATIOS, horizon=H)
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=1e-3)
    td = batch(b=32)
    first = last = None
    for _ in range(60):
        losses = loss_fn(td)
        total = losses["loss_policy"] + losses["loss_ratio"]
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        first = float(total.detach()) if first is None else first
        last = float(total.detach())
    assert last < 0.7 * first


def test_act_rejects_the_average_stage_and_bad_input():
    policy = make_policy()
    with pytest.raises(ValueError, match="conditional policy trains on one target"):
        AutoSpeedLoss(policy, RatioHead(32, RATIOS), ratios=RATIOS, horizon=H, stage="average")
    with pytest.raises(ValueError, match=r"must be shaped \[\*B, 10\]"):
        policy(TensorDict({"observation": torch.randn(2, 9)}, [2]))
    with pytest.raises(ValueError, match=r"target chunk must be shaped \(2, 8, 3\)"):
        policy.conditional_loss(
            TensorDict({"observation": torch.randn(2, OBS)}, [2]), torch.randn(2, 7, 3), None
        )
    multi = make_policy(task_count=3)
    with pytest.raises(KeyError, match="task id 'task' is missing"):
        multi(TensorDict({"observation": torch.randn(2, OBS)}, [2]))
    out = multi(
        TensorDict({"observation": torch.randn(2, OBS), "task": torch.tensor([[0], [2]])}, [2])
    )
    assert out["vla_action", "chunk"].shape == (2, H, ACTION)


def test_act_reads_only_the_chosen_dims():
    loc, scale = torch.randn(OBS), torch.rand(OBS) + 0.5
    dims = [0, 1, 2, 7, 8]
    policy = make_policy(obs_loc=loc, obs_scale=scale, obs_dims=dims).eval()
    observation = torch.randn(5, OBS)
    out = policy(TensorDict({"observation": observation}, [5]))
    expected, _, _ = policy.model(((observation - loc) / scale)[:, dims])
    torch.testing.assert_close(out["vla_action", "chunk"], expected)
