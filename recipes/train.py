"""Train one method on the demonstrations: vanilla (ratios [1.0]) or AutoSpeed.

    python recipes/train.py --config recipes/configs/metaworld_quick.yaml method=autospeed \
        [key=value ...]

Collects the demonstrations first if they are not there (``data.source`` metaworld or
aloha); ``data.source=imported`` trains on what ``recipes/import_data.py`` wrote to
``data.dir``. Writes ``<out_dir>/<method>/``: ``checkpoint.pt`` (the policy, its ratio head
and the speed spec, ``torch.load(weights_only=True)``; a rerun resumes from it and a complete
one is left as it is), ``train_time.json`` and torchrl CSV logs. ``train.init_from`` (a
checkpoint) starts a new run from that run's policy weights (e.g. AutoSpeed fine-tuned from
vanilla) with a fresh ratio head and optimiser.

``train.device`` (``auto``: a GPU when torch sees one) is where the policy trains; the
demonstrations stay in CPU memory and each batch is moved to it. Data parallel on N
processes: ``torchrun --nproc_per_node=N recipes/train.py ...`` (gloo on CPU, NCCL between
GPUs, one GPU per process; see :mod:`autospeed_rl.distributed`). Each rank trains on its
share of every ``train.batch_size`` batch and rank 0 writes the logs and checkpoints; with a
deterministic loss the run is the one process's run at the same batch, up to float rounding
(a sampling head's draws differ), and it resumes the same way. ``train.compile`` and
``train.precision`` (:mod:`autospeed_rl.acceleration`) compile the policy's tensor modules
and run the loss under autocast.
"""

import json
import time
from pathlib import Path

import torch
import torch.distributed as dist
from omegaconf import OmegaConf
from torchrl.record.loggers import CSVLogger

from autospeed_rl._progress import progress_bar
from autospeed_rl.acceleration import autocast, compile_policy, grad_scaler
from autospeed_rl.checkpoint import read_checkpoint, save_checkpoint
from autospeed_rl.config import RESUME_MAY_CHANGE, load_config, resume_changes
from autospeed_rl.distributed import (
    any_rank,
    data_parallel,
    init_distributed,
    mean_over_ranks,
    rank_random_stream,
    rank_zero_first,
    training_device,
)
from autospeed_rl.locks import acquire_folder_lock
from autospeed_rl.makers import (
    candidate_bounds,
    image_statistics,
    make_demonstrations,
    make_loss,
    make_optimizer,
    make_policy,
    make_schedule,
    make_training_buffer,
    oracle_errors,
    policy_cameras,
    speed_spec,
)
from autospeed_rl.modules import load_backbone_weights, observation_stats
from autospeed_rl.report import STAGE_NAMES

# ---- config ----------------------------------------------------------------------------
cfg = load_config(description=__doc__.splitlines()[0])
method = cfg.method
try:  # where and how the steps are computed
    device = training_device(cfg.train.device)
    mixed_precision = autocast(cfg.train.precision, device)
    scaler = grad_scaler(cfg.train.precision, device)
except ValueError as error:
    raise SystemExit(str(error)) from None
rank, world_size = init_distributed(device)  # (0, 1) unless torchrun started this process
writer = rank == 0  # of the logs and checkpoints
run_dir = Path(cfg.out_dir) / method
run_dir.mkdir(parents=True, exist_ok=True)
if writer:
    try:  # one run per folder: held until this process exits
        run_lock = acquire_folder_lock(run_dir, f"train.py {method}")
    except RuntimeError as error:
        raise SystemExit(str(error)) from None
checkpoint_path = run_dir / "checkpoint.pt"

# ---- data and the speed spec -------------------------------------------------------------
with rank_zero_first():  # rank 0 collects them if they are not there; the others read them
    rows, meta = make_demonstrations(cfg)
spec = speed_spec(cfg, meta, method)
try:
    cameras = policy_cameras(cfg, meta)  # what the policy sees of the recorded cameras
    buffer = make_training_buffer(
        rows, spec, cfg.train.batch_size, cameras=cameras, rank=rank, world_size=world_size,
        out_of_bounds=candidate_bounds(cfg, method),
    )  # fmt: skip
except ValueError as error:
    raise SystemExit(str(error)) from None

# ---- the run's own checkpoint, to resume (checked before anything is built from it) -------
state = None
if checkpoint_path.exists():
    try:
        state = read_checkpoint(checkpoint_path)
    except ValueError as error:  # unreadable, or of another version
        raise SystemExit(str(error)) from None
    if state["spec"] != spec.to_dict() or state["method"] != method:
        raise SystemExit(
            f"{checkpoint_path} was trained as {state['method']} with the speed spec "
            f"{state['spec']} but this config and dataset give {method} with "
            f"{spec.to_dict()}: use another out_dir, or the run's own settings to resume it."
        )
    changes = resume_changes(state["config"], cfg)
    if state["meta"] != meta:
        changes.append(f"the dataset in {cfg.data.dir} (its meta.json differs)")
    if changes:
        raise SystemExit(
            f"{checkpoint_path}: resuming would change the run: {'; '.join(changes)}. Resume "
            f"with the run's own settings (only {', '.join(RESUME_MAY_CHANGE)} may change), "
            "or use another out_dir."
        )

# ---- policy, ratio head, loss, optimiser, schedule -----------------------------------------
torch.manual_seed(cfg.seed)
loc, scale = observation_stats(rows["observation"])
policy, ratio_head = make_policy(cfg, meta, spec, loc, scale, image_statistics(cfg, rows, meta))
# on the device before the loss is built: the loss keeps its own references to the policy's
# buffers, and moving it afterwards would leave the policy's (what checkpoints save, what
# loading fills) apart from the loss's (what training updates: batch-norm statistics)
policy.to(device)
if ratio_head is not None:
    ratio_head.to(device)
scores = oracle_seconds = None  # autospeed.scorer=oracle: the selection reads an oracle's errors
if method == "autospeed" and cfg.autospeed.scorer == "oracle":
    if state is not None:  # a resumed run selects from the errors it began with
        scores = state.get("oracle_errors")
        if scores is None:
            raise SystemExit(
                f"{checkpoint_path} predates checkpoints keeping the oracle's errors: its "
                "run cannot go on with the errors it began with. Retrain it (another out_dir)."
            )
    else:
        oracle_began = time.perf_counter()
        try:
            scores = oracle_errors(cfg, rows, meta, spec)
        except ValueError as error:
            raise SystemExit(str(error)) from None
        oracle_seconds = time.perf_counter() - oracle_began
if cfg.train.compile:  # in place: the parameters keep their names (and checkpoints theirs)
    compile_policy(policy)
loss_fn = make_loss(cfg, policy, ratio_head, spec, num_rows=len(buffer), oracle_errors=scores)
loss_fn = loss_fn.to(device)
optimizer = make_optimizer(cfg, loss_fn)  # of the parameters where they train
schedule = make_schedule(cfg, policy, spec)
# the ranks start alike (the same seed) and DDP averages their gradients
model = data_parallel(loss_fn, device) if world_size > 1 else loss_fn

# ---- resume this run, or start from another run's policy ----------------------------------
start = 0
if state is not None:
    start = state["step"]
    if start < cfg.train.steps:  # to go on (a complete run is left as it is)
        policy.load_state_dict(state["policy"])
        if ratio_head is not None:
            ratio_head.load_state_dict(state["ratio_head"])
        optimizer.load_state_dict(state["optimizer"])
        try:
            schedule.load_state_dict(state["schedule"])
        except ValueError as error:  # a checkpoint written before the schedule kept its stages
            raise SystemExit(
                f"{checkpoint_path}: {error} Retrain it, or use another out_dir."
            ) from None
        if state.get("grad_scaler") and scaler.is_enabled():  # fp16 goes on at its scale
            scaler.load_state_dict(state["grad_scaler"])
        torch.set_rng_state(state["rng"])
        if device.type == "cuda" and state.get("cuda_rng") is not None:  # None: a CPU run's
            torch.cuda.set_rng_state(state["cuda_rng"], device)
elif cfg.train.init_from:
    if cfg.model.image.weights is not None:
        raise SystemExit(
            "train.init_from and model.image.weights both set the image encoder's weights: "
            "choose one."
        )
    try:
        policy.load_state_dict(read_checkpoint(cfg.train.init_from)["policy"])
    except RuntimeError as error:  # a tensor of another shape, or another architecture
        raise SystemExit(
            f"train.init_from={cfg.train.init_from}: its policy does not match this "
            f"config's (model.*): {str(error).splitlines()[0]}"
        ) from None
elif cfg.model.image.weights is not None:  # a pretrained image encoder
    if not cameras:
        raise SystemExit("model.image.weights is set, but the policy sees no camera.")
    try:
        load_backbone_weights(policy.camera_encoder.backbone, cfg.model.image.weights)
    except (OSError, ValueError) as error:
        raise SystemExit(str(error)) from None

# ---- the loop ------------------------------------------------------------------------------
logger = CSVLogger(exp_name=method, log_dir=str(run_dir / "logs")) if writer else None
bar = progress_bar(
    range(start, cfg.train.steps), desc=f"train {method}", enabled=cfg.progress and writer
)
began = time.perf_counter()
for step in bar:
    schedule.step(loss_fn)  # the loss's stage: average, select or follow
    batch = buffer.sample().to(device)  # the global generator: every rank draws the same indices
    with rank_random_stream(device), mixed_precision:  # ... and its own noise for its share
        losses = model(batch)
    terms = {k: v for k, v in losses.items() if k.startswith("loss_")}
    bad = {k: float(v) for k, v in terms.items() if not torch.isfinite(v).all()}
    if any_rank(bool(bad)):  # before the update: the last checkpoint stays the last good state
        where = f"the loss terms {bad}" if bad else "another rank's loss terms"
        raise SystemExit(f"step {step}: {where} are not finite; training stopped.")
    total = sum(terms.values())
    optimizer.zero_grad()
    scaler.scale(total).backward()  # outside autocast, as torch.amp asks
    scaler.step(optimizer)
    scaler.update()

    # ---- logging and checkpoints ----------------------------------------------------------
    last = step == cfg.train.steps - 1
    if step % cfg.train.log_every == 0 or last:
        scalars = {k: float(v.detach()) for k, v in losses.items() if v.numel() == 1}
        if "stage" in batch.keys():  # scripted data: does the selection tell the stages apart?
            selected, stages = losses["selected_ratio"].reshape(-1), batch["stage"].reshape(-1)
            for stage, name in STAGE_NAMES:  # sums and counts: the ranks' shares add up
                scalars[f"selected_ratio_{name}"] = float(selected[stages == stage].sum())
                scalars[f"rows_{name}"] = float((stages == stage).sum())
        metrics = mean_over_ranks(scalars)  # the whole batch's means, not rank 0's share's
        for _, name in STAGE_NAMES:  # the mean selected ratio over the batch's rows of a stage
            total = metrics.pop(f"selected_ratio_{name}", 0.0)
            if rows := metrics.pop(f"rows_{name}", 0.0):
                metrics[f"selected_ratio_{name}"] = total / rows
        if writer:
            for name, value in metrics.items():
                logger.log_scalar(name, value, step=step)
            bar.set_postfix(
                loss=f"{metrics['loss_policy']:.4f}",
                ratio=f"{metrics['selected_ratio_mean']:.2f}",
                refresh=False,
            )
    if writer and ((step + 1) % cfg.train.checkpoint_every == 0 or last):
        save_checkpoint(
            checkpoint_path,
            policy=policy,
            ratio_head=ratio_head,
            spec=spec,
            method=method,
            config=OmegaConf.to_container(cfg, resolve=True),
            meta=meta,
            step=step + 1,
            optimizer=optimizer,
            schedule=schedule,
            device=device,
            oracle_errors=scores,
            grad_scaler=scaler,
        )
if writer and start < cfg.train.steps:  # a complete run keeps the time of the run that made it
    seconds = time.perf_counter() - began
    (run_dir / "train_time.json").write_text(
        json.dumps(
            {
                "seconds": seconds,
                "oracle_seconds": oracle_seconds,  # null unless autospeed.scorer=oracle
                "steps": cfg.train.steps - start,
                "device": str(device),
                "processes": world_size,
            }
        )
    )
if world_size > 1:
    dist.destroy_process_group()
if writer:
    print(f"{method}: {checkpoint_path}")
