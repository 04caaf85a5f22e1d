"""ACT under AutoSpeed: selecting with the prior chunk (what ACTChunkPolicy does) or the posterior.

    python benchmarks/act_selection.py --config recipes/configs/aloha_transfer_cube.yaml \
        --steps 300

Trains the config's ACT with AutoSpeedLoss (prior selection) for ``--steps`` on the config's
demonstrations (collected first if needed), then scores the M candidates of held-out batches
both ways and prints:

- prior: ``E_m = MSE(decode(o, z = 0), a_m)``, the chunk that is executed;
- posterior: ``E_m = MSE(decode(o, mu(q(z | o, a_m))), a_m)``, each candidate reconstructed
  from its own latent;

with the spread of ``E_m`` across candidates (std / mean), the composite-cost selection
histogram over the ratios, how often both pick the same candidate, and the scoring time.
"""

import argparse
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from autospeed_rl.config import make_config
from autospeed_rl.makers import (
    image_statistics,
    make_demonstrations,
    make_policy,
    make_training_buffer,
    policy_cameras,
    speed_spec,
)
from autospeed_rl.modules import observation_stats
from autospeed_rl.objectives import AutoSpeedLoss, composite_cost, select_candidates

# ---- config ----------------------------------------------------------------------------
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--config", default="recipes/configs/aloha_transfer_cube.yaml")
parser.add_argument("--steps", type=int, default=300)
parser.add_argument("--batches", type=int, default=10)
args = parser.parse_args()
cfg = make_config(args.config, ["progress=false"])
torch.manual_seed(0)

# ---- train with prior selection -------------------------------------------------------------
rows, meta = make_demonstrations(cfg)
spec = speed_spec(cfg, meta, "autospeed")
loc, scale = observation_stats(rows["observation"])
policy, ratio_head = make_policy(cfg, meta, spec, loc, scale, image_statistics(cfg, rows, meta))
loss_fn = AutoSpeedLoss.from_spec(policy, ratio_head, spec)
optimizer = torch.optim.AdamW(loss_fn.parameters(), lr=cfg.train.lr, weight_decay=1e-4)
cameras = policy_cameras(cfg, meta)
buffer = make_training_buffer(rows, spec, cfg.train.batch_size, cameras=cameras)
began = time.perf_counter()
for _ in range(args.steps):
    losses = loss_fn(buffer.sample())
    optimizer.zero_grad()
    (losses["loss_policy"] + losses["loss_ratio"]).backward()
    optimizer.step()
elapsed = time.perf_counter() - began
print(f"{Path(args.config).name}: trained {args.steps} steps in {elapsed:.0f} s")


# ---- score held-out batches both ways -------------------------------------------------------
def prior_errors(td: TensorDict, candidates: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
    chunk = policy(td.select("observation", "task").clone())["vla_action", "chunk"]
    return masked_mse(chunk.unsqueeze(-3), candidates, pad)


def posterior_errors(td: TensorDict, candidates: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
    observation = policy._model_input(td)
    errors = []
    for m in range(candidates.shape[-3]):
        # the posterior mean as the latent: no sampling noise in the score
        _, mu, _ = policy.model(observation, candidates[..., m, :, :])
        errors.append(masked_mse(decode(observation, mu), candidates[..., m, :, :], pad[..., m, :]))
    return torch.stack(errors, -1)


def decode(observation: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """ACTModel's decoder at a given latent (its forward only offers z = 0 or a sample)."""
    model = policy.model
    memory = torch.stack([model.obs_proj(observation), model.latent_out_proj(z)], dim=-2)
    queries = model.action_queries.weight.expand(observation.shape[0], -1, -1)
    return model.action_head(model.transformer_decoder(queries, memory))


def masked_mse(chunk: torch.Tensor, target: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
    valid = (~pad).to(chunk.dtype)
    squared = (chunk - target).pow(2).mean(-1)
    return (squared * valid).sum(-1) / valid.sum(-1).clamp(min=1)


policy.eval()
stats = {"prior": [], "posterior": []}
timing = {"prior": 0.0, "posterior": 0.0}
with torch.no_grad():
    for _ in range(args.batches):
        td = buffer.sample()
        candidates, pad = td["autospeed", "candidates"], td["autospeed", "candidates_is_pad"]
        feasible = td["autospeed", "feasible"] & ~pad.all(-1)
        for name, score in (("prior", prior_errors), ("posterior", posterior_errors)):
            start = time.perf_counter()
            errors = score(td, candidates, pad)
            timing[name] += time.perf_counter() - start
            cost = composite_cost(errors, spec.ratios, spec.horizon, spec.w)
            index = select_candidates(cost, feasible, ratios=spec.ratios)
            stats[name].append((errors, index))

for name in ("prior", "posterior"):
    errors = torch.cat([e for e, _ in stats[name]])
    index = torch.cat([i for _, i in stats[name]])
    spread = (errors.std(-1) / errors.mean(-1)).mean()
    histogram = torch.bincount(index, minlength=len(spec.ratios)).float() / index.numel()
    print(
        f"{name:9s} E_m mean {errors.mean():.4f}  spread across candidates {spread:.3f}  "
        f"scoring {1000 * timing[name] / args.batches:.1f} ms/batch  selections "
        + " ".join(f"{r}:{h:.2f}" for r, h in zip(spec.ratios, histogram.tolist(), strict=True))
    )
pairs = zip(stats["prior"], stats["posterior"], strict=True)
same = torch.cat([prior == posterior for (_, prior), (_, posterior) in pairs])
print(f"both pick the same candidate for {same.float().mean():.2f} of the samples")
