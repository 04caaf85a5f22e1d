"""DemoSpeedup: demonstrations downsampled where a proxy policy's action entropy is high.

    python recipes/demospeedup.py --config recipes/configs/metaworld_quick.yaml [key=value ...]

An independent implementation of Guo et al. (2025), the peer method of ``compare.py``'s
``methods=[..., demospeedup]`` (settings under ``demospeedup.*``):

1. a proxy policy that can be sampled (``demospeedup.proxy_head``, vanilla, the config's
   budget) is trained on the demonstrations with ``recipes/train.py``;
2. at every demonstration step, the proxy samples ``demospeedup.samples`` chunks at each of
   the ``H`` steps whose chunks cover it, and the entropy of the pooled actions (each dim
   scaled by its standard deviation over the dataset) is estimated by a Gaussian KDE
   (``demospeedup.bandwidth``);
3. each demonstration is split into precise and casual stretches by HDBSCAN over its
   z-scored (time, entropy) (``demospeedup.min_cluster_size``; low-entropy clusters are
   precise) and downsampled: every ``demospeedup.casual_factor``-th frame of a casual
   stretch, every ``precise_factor``-th of a precise one, the moves between kept frames
   merged (:func:`~autospeed_rl.data.downsample.downsample`);
4. the policy (``model.*``) is trained again on the downsampled demonstrations with
   ``recipes/train.py method=demospeedup`` and is executed with ACT's temporal ensembling.

Where this departs from DemoSpeedup's public code: they keep every observation and
downsample only each sample's future actions, and halve the chunk length for the retrained
policy; here whole demonstrations are downsampled and the chunk length stays ``model.horizon``
(the chunks then cover 2 to 4 times as much of the task). The segmentation's departures are
in :func:`~autospeed_rl.demospeedup.precise_stretches`.

Writes ``<out_dir>/demospeedup/``: ``proxy/vanilla/`` (the proxy's run), ``labels.npz`` (per
demonstration step: entropy, precise, and the scripted stage where the data has one; plain
arrays), ``labels.png`` (entropy against the stages, one demonstration per task), ``data/``
(the downsampled demonstrations) and the retrained run (``checkpoint.pt``, logs). A
finished run is left as it is, its labels and dataset kept: nothing is sampled again.
"""

import hashlib
import json
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from omegaconf import OmegaConf

from autospeed_rl.checkpoint import load_checkpoint, read_checkpoint
from autospeed_rl.config import load_config
from autospeed_rl.data.downsample import downsample, segment_frames
from autospeed_rl.data.storage import write_demonstrations
from autospeed_rl.demospeedup import precise_stretches, step_entropy, step_samples, stretch_factors
from autospeed_rl.launch import run_script
from autospeed_rl.locks import acquire_folder_lock
from autospeed_rl.makers import make_demonstrations

# ---- config ----------------------------------------------------------------------------
cfg = load_config(description=__doc__.splitlines()[0])
settings = cfg.demospeedup
run_dir = Path(cfg.out_dir) / "demospeedup"
train_py = Path(__file__).with_name("train.py")
overrides = [arg for arg in sys.argv[1:] if not arg.startswith(("method=", "out_dir="))]

# a finished run is only resumed with its own settings: they made its dataset
checkpoint = run_dir / "checkpoint.pt"
if checkpoint.exists():
    made_with = read_checkpoint(checkpoint)["meta"].get("demospeedup")
    if made_with != OmegaConf.to_container(settings):
        raise SystemExit(
            f"{checkpoint} was trained on demonstrations made with demospeedup={made_with}, not "
            f"{OmegaConf.to_container(settings)}: use another out_dir, or its own settings."
        )
try:  # the dataset this run writes: one writer (held until this process exits)
    data_lock = acquire_folder_lock(run_dir / "data", "recipes/demospeedup.py")
except RuntimeError as error:
    raise SystemExit(str(error)) from None


def retrain():
    """``train.py`` on the downsampled demonstrations (a finished run is left as it is)."""
    run_script(train_py, *overrides, f"out_dir={cfg.out_dir}", "method=demospeedup",
               "data.source=imported", f"data.dir={run_dir / 'data'}", check=True)  # fmt: skip


def source_digest() -> str | None:
    """The sha256 of the source demonstrations' meta.json (None before they are collected)."""
    path = Path(cfg.data.dir) / "meta.json"
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None


# a finished run of these source demonstrations keeps its labels and dataset: nothing is
# sampled again (train.py still checks that the config may resume it)
made, source = run_dir / "data" / "meta.json", source_digest()
if (
    source is not None
    and checkpoint.exists()
    and read_checkpoint(checkpoint)["step"] >= cfg.train.steps
    and made.exists()
    and json.loads(made.read_text()).get("source_meta_sha256") == source
):
    retrain()
    raise SystemExit(0)

# ---- 1. the proxy: a sampling policy trained on the demonstrations as they are -------------
rows, meta = make_demonstrations(cfg)
proxy_dir = run_dir / "proxy"
run_script(train_py, *overrides, f"out_dir={proxy_dir}", "method=vanilla",
           f"data.dir={cfg.data.dir}", f"model.head={settings.proxy_head}", check=True)  # fmt: skip
proxy = load_checkpoint(proxy_dir / "vanilla" / "checkpoint.pt")

# ---- 2. the entropy of the proxy's actions at every demonstration step ---------------------
torch.manual_seed(cfg.seed)
actions, valid = step_samples(
    proxy.policy, rows, samples=settings.samples, horizon=proxy.spec.horizon
)
scale = rows["action"].std(dim=0).clamp_min(1e-6)  # each dim in units of its spread
entropy = step_entropy(actions / scale, valid, settings.bandwidth)

# ---- 3. precise and casual stretches, then the downsampled demonstrations ------------------
episode = rows["episode"]
precise = torch.zeros(len(rows), dtype=torch.bool)
episodes = []
for index in episode.unique().tolist():
    steps = (episode == index).nonzero().squeeze(-1)
    precise[steps] = precise_stretches(entropy[steps], min_cluster_size=settings.min_cluster_size)
    factors = stretch_factors(
        precise[steps],
        casual_factor=settings.casual_factor,
        precise_factor=settings.precise_factor,
    )
    kept = segment_frames(factors)
    episodes.append(downsample(rows[steps], kept, delta_dims=meta["delta_dims"]))
fast = torch.cat(episodes)
written = {k: v for k, v in meta.items() if k not in ("episodes", "steps", "mean_episode_length")}
write_demonstrations(
    fast,
    {
        **written,
        "source": "demospeedup",
        "demospeedup": OmegaConf.to_container(settings),
        "downsampled_from": cfg.data.dir,
        "source_meta_sha256": source_digest(),
    },
    run_dir / "data",
)
labels = {"entropy": entropy.numpy(), "precise": precise.numpy(), "episode": episode.numpy()}
if "stage" in rows.keys():
    labels["stage"] = rows["stage"].numpy()
np.savez(run_dir / "labels.npz", **labels)
print(
    f"demospeedup: {int(precise.sum())} of {len(rows)} steps precise; {len(rows)} steps "
    f"downsampled to {len(fast)} ({len(fast) / len(rows):.2f})"
)

# ---- the labels against the scripted stages, one demonstration per task -------------------
tasks = meta["tasks"]
fig, axes = plt.subplots(len(tasks), 1, figsize=(9, 2.2 * len(tasks)), squeeze=False)
for ax, task_id in zip(axes[:, 0], range(len(tasks)), strict=True):
    first = int(episode[rows["task"].reshape(-1) == task_id][0])
    steps = (episode == first).nonzero().squeeze(-1)
    time = np.arange(len(steps))
    ax.plot(time, entropy[steps].numpy(), color="tab:blue", label="entropy")
    ax.fill_between(time, 0, 1, where=precise[steps].numpy(), color="tab:green", alpha=0.3,
                    transform=ax.get_xaxis_transform(), label="precise")  # fmt: skip
    if "stage" in labels:
        ax.fill_between(time, 0, 0.15, where=labels["stage"][steps.numpy()] == 1,
                        color="orange", alpha=0.6, transform=ax.get_xaxis_transform(),
                        label="near contact (scripted)")  # fmt: skip
    ax.set(title=f"{tasks[task_id]}: episode {first}", ylabel="entropy (nats)")
    ax.legend(loc="upper right", fontsize=7)
axes[-1, 0].set_xlabel("demonstration step")
fig.tight_layout()
fig.savefig(run_dir / "labels.png", dpi=110)
plt.close(fig)

# ---- 4. the policy retrained on the downsampled demonstrations -----------------------------
retrain()
