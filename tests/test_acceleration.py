"""train.compile and train.precision: the compiled policy computes what the eager one does, and
autocast lowers the products but not the selection's arithmetic."""

from pathlib import Path

import numpy as np
import pytest
import torch
from launch import run_script
from tensordict import TensorDict
from torch import nn

from autospeed_rl.acceleration import autocast, compile_policy, grad_scaler
from autospeed_rl.modules import ACTChunkPolicy, RatioHead, make_chunk_policy
from autospeed_rl.objectives import AutoSpeedLoss

RATIOS = [0.8, 1.0, 1.5, 2.0]
B, H, D, OBS = 6, 4, 3, 5
CPU = torch.device("cpu")
ROOT = Path(__file__).resolve().parents[1]

POLICIES = {
    "regression": lambda: make_chunk_policy(OBS, D, H, hidden=16, feature_dim=16),
    "flow": lambda: make_chunk_policy(
        OBS, D, H, head="flow", num_steps=2, hidden=16, feature_dim=16
    ),
    # no dropout: a compiled graph draws its masks from its own generator
    "act": lambda: ACTChunkPolicy(
        OBS, D, H, hidden_dim=16, nheads=2, num_encoder_layers=1, num_decoder_layers=1, dropout=0.0
    ),
}


def batch():
    generator = torch.Generator().manual_seed(1)
    return TensorDict(
        {
            "observation": torch.randn(B, OBS, generator=generator),
            ("autospeed", "candidates"): torch.randn(B, len(RATIOS), H, D, generator=generator),
            ("autospeed", "feasible"): torch.ones(B, len(RATIOS), dtype=torch.bool),
        },
        [B],
    )


def loss_of(kind, stage="select"):
    torch.manual_seed(0)
    policy = POLICIES[kind]()
    head = RatioHead(policy.feature_dim, RATIOS)
    return policy, AutoSpeedLoss(policy, head, ratios=RATIOS, horizon=H, stage=stage)


def step(loss_fn, data):
    """The loss terms and the gradients of one step (one draw for a generative head)."""
    torch.manual_seed(2)
    out = loss_fn(data)
    loss_fn.zero_grad()
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    grads = {n: p.grad.clone() for n, p in loss_fn.named_parameters() if p.grad is not None}
    return out, grads


@pytest.mark.parametrize(
    "kind, stage",
    [("regression", "select"), ("flow", "select"), ("flow", "average"), ("act", "select")],
)
def test_a_compiled_policy_trains_as_the_eager_one(kind, stage):
    # aot_eager: Dynamo's graphs and AOTAutograd's backward, without inductor's code
    # generation (minutes for these modules on a CPU; benchmarks/train_step.py runs it)
    eager_policy, eager = loss_of(kind, stage)
    compiled_policy, compiled = loss_of(kind, stage)
    names = compile_policy(compiled_policy, backend="aot_eager")
    assert names == compiled_policy.compile_targets
    assert all("forward" in vars(compiled_policy.get_submodule(n)) for n in names)
    assert compiled_policy.state_dict().keys() == eager_policy.state_dict().keys()
    data = batch()
    for _ in range(2):  # the second step runs what the first compiled
        expected, expected_grads = step(eager, data.clone())
        out, grads = step(compiled, data.clone())
        torch.testing.assert_close(out["selected_index"], expected["selected_index"])
        for key in ("loss_policy", "loss_ratio", "candidate_errors"):
            torch.testing.assert_close(out[key], expected[key], msg=key)
        assert grads.keys() == expected_grads.keys() and grads
        for name, grad in grads.items():
            torch.testing.assert_close(grad, expected_grads[name], msg=name)


def test_compile_refuses_a_module_without_targets_or_with_a_wrong_one():
    with pytest.raises(ValueError, match="Linear names no compile_targets"):
        compile_policy(nn.Linear(2, 2))

    class Named(nn.Linear):
        compile_targets = ["trunk"]

    with pytest.raises(ValueError, match="names 'trunk', which it does not have"):
        compile_policy(Named(2, 2))


def test_bf16_lowers_the_products_and_keeps_the_selection_arithmetic_in_fp32():
    _, loss_fn = loss_of("regression")
    data = batch()
    reference = loss_fn(data)
    with autocast("bf16", CPU):
        out = loss_fn(data)
        chunk = loss_fn.policy(data.select("observation").clone())["vla_action", "chunk"]
    assert chunk.dtype == torch.bfloat16  # the products ran in bf16
    for key in ("candidate_errors", "cost", "loss_policy", "selected_ratio"):
        assert out[key].dtype == torch.float32, key
    exact = np.asarray(RATIOS, dtype=np.float32)
    np.testing.assert_array_equal(
        out["selected_ratio"].numpy(), exact[out["selected_index"].numpy()]
    )
    # the errors from a bf16 prediction: within bf16's resolution of the fp32 ones
    torch.testing.assert_close(
        out["candidate_errors"], reference["candidate_errors"], rtol=0.05, atol=1e-3
    )
    # the cost is the composite cost of those fp32 errors, J = E / (w + log(H r)) at w = 0
    expected_cost = out["candidate_errors"] / torch.log(H * torch.tensor(RATIOS))
    torch.testing.assert_close(out["cost"], expected_cost)


def test_the_precisions_are_checked_and_only_fp16_scales():
    with pytest.raises(ValueError, match=r"train.precision must be one of .*got 'fp8'"):
        autocast("fp8", CPU)
    with pytest.raises(ValueError, match="train.precision=fp16 needs a GPU"):
        grad_scaler("fp16", CPU)
    assert not grad_scaler("bf16", CPU).is_enabled() and grad_scaler("fp32", CPU).state_dict() == {}


def test_train_py_refuses_fp16_on_a_cpu_before_it_collects(tmp_path):
    config = ROOT / "recipes" / "configs" / "metaworld_quick.yaml"
    result = run_script(
        ROOT / "recipes" / "train.py", "--config", config, f"out_dir={tmp_path}",
        "train.device=cpu", "train.precision=fp16", "method=vanilla",
    )  # fmt: skip
    assert result.returncode == 1
    assert "train.precision=fp16 needs a GPU (training on cpu)" in result.stderr
    assert not any(tmp_path.iterdir())  # nothing collected, nothing written
