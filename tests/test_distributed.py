"""Data-parallel training: torchrun with 2 gloo ranks takes the steps one process takes; the
training device (a GPU when there is one)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from launch import run_script
from test_storage import demonstrations

from autospeed_rl.data.storage import write_demonstrations
from autospeed_rl.distributed import (
    ShardSampler,
    process_group_backend,
    rank_random_stream,
    training_device,
)
from autospeed_rl.makers import make_training_buffer
from autospeed_rl.spec import SpeedSpec

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "recipes" / "configs" / "metaworld_quick.yaml"
# gloo ranks on the CPU, also on a machine with fewer GPUs than ranks
ON_CPU = ("train.device=cpu",)


def train(data, out, ranks, *overrides):
    """train.py on ``ranks`` processes (torchrun when more than one)."""
    script = ROOT / "recipes" / "train.py"
    args = [
        "--config", str(CONFIG), f"out_dir={out}", f"data.dir={data}", "data.source=imported",
        "env.name=none", "method=autospeed", "train.batch_size=8", "train.log_every=1",
        "train.checkpoint_every=3", "progress=false", *overrides,
    ]  # fmt: skip
    if ranks == 1:
        return run_script(script, *args, timeout=600)
    torchrun = ["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}"]
    command = [sys.executable, *torchrun, str(script), *args]
    return subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=600)


def trained(out):
    state = torch.load(out / "autospeed" / "checkpoint.pt", weights_only=True)
    return state["step"], {**state["policy"], **state["ratio_head"]}


def assert_trained_alike(out, reference):
    """The runs in ``out`` and ``reference`` took the same steps (same weights and logged
    losses, up to float rounding)."""
    (step, weights), (reference_step, reference_weights) = trained(out), trained(reference)
    assert step == reference_step and weights.keys() == reference_weights.keys()
    for name, value in reference_weights.items():
        torch.testing.assert_close(weights[name], value, rtol=1e-5, atol=1e-6, msg=name)
    losses = [
        [
            float(line.split(",")[1])
            for f in sorted((run / "autospeed" / "logs").rglob("loss_policy.csv"))
            for line in f.read_text().split()
        ]
        for run in (out, reference)
    ]
    assert len(losses[0]) == len(losses[1]) == step
    torch.testing.assert_close(
        torch.tensor(losses[0]), torch.tensor(losses[1]), rtol=1e-5, atol=1e-6
    )


def test_the_shares_of_the_ranks_are_the_one_process_batch():
    from torchrl.data import LazyTensorStorage, RandomSampler

    storage = LazyTensorStorage(50)
    storage.set(torch.arange(50), torch.arange(50))
    torch.manual_seed(3)
    whole, _ = RandomSampler().sample(storage, 12)
    shares = []
    for rank in range(3):
        torch.manual_seed(3)  # every rank is seeded alike
        shares.append(ShardSampler(rank, 3).sample(storage, 4)[0])
    torch.testing.assert_close(torch.cat(shares), whole, rtol=0, atol=0)
    with pytest.raises(ValueError, match="need 0 <= rank < world_size, got rank=2, 2"):
        ShardSampler(2, 2)


def test_each_rank_samples_its_share_of_the_training_batch():
    rows, meta = demonstrations(lengths=(30, 40))
    spec = SpeedSpec(ratios=(1.0, 2.0), horizon=4, action_dim=2)
    torch.manual_seed(0)
    whole = make_training_buffer(rows, spec, 8).sample()
    for rank in range(2):
        torch.manual_seed(0)
        share = make_training_buffer(rows, spec, 8, rank=rank, world_size=2).sample()
        assert share.batch_size == (4,)
        for key in (("vla_action", "chunk"), "observation"):
            torch.testing.assert_close(share[key], whole[key][4 * rank : 4 * rank + 4])


@pytest.mark.slow
def test_two_gloo_ranks_train_and_resume_as_one_process(tmp_path):
    rows, meta = demonstrations(lengths=(30, 40, 35))
    data = write_demonstrations(rows, meta, tmp_path / "data")

    one = train(data, tmp_path / "one", 1, "train.steps=6", *ON_CPU)
    assert one.returncode == 0, one.stderr[-2000:]
    two = train(data, tmp_path / "two", 2, "train.steps=3", *ON_CPU)  # stopped at step 3 ...
    assert two.returncode == 0, two.stderr[-2000:]
    assert trained(tmp_path / "two")[0] == 3
    two = train(data, tmp_path / "two", 2, "train.steps=6", *ON_CPU)  # ... resumed by both
    assert two.returncode == 0, two.stderr[-2000:]

    # the logged losses are the whole batch's (the ranks' shares averaged)
    assert_trained_alike(tmp_path / "two", tmp_path / "one")
    assert trained(tmp_path / "one")[0] == 6


def test_a_batch_that_does_not_split_into_equal_shares_is_refused():
    # the check train.py's ranks meet first, before any rank trains (train.py turns the
    # ValueError into its exit message, as for every buffer option)
    rows, meta = demonstrations(lengths=(30, 30))
    spec = SpeedSpec(ratios=(1.0, 2.0), horizon=4, action_dim=2)
    with pytest.raises(ValueError, match="train.batch_size=7 must divide into 2 equal shares"):
        make_training_buffer(rows, spec, 7, rank=1, world_size=2)


@pytest.mark.slow
def test_every_stage_of_a_generative_head_trains_on_two_ranks(tmp_path):
    # the follow stage trains no ratio head: DDP must be told which parameters sat out
    rows, meta = demonstrations(lengths=(30, 40))
    data = write_demonstrations(rows, meta, tmp_path / "data")
    result = train(data, tmp_path / "out", 2, "train.steps=10", "model.head=flow", *ON_CPU)
    assert result.returncode == 0, result.stderr[-2000:]
    state = torch.load(tmp_path / "out" / "autospeed" / "checkpoint.pt", weights_only=True)
    assert state["step"] == 10 and state["schedule"]


def _draws(rank, store, out):
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=2)
    torch.manual_seed(0)
    with rank_random_stream():
        own = torch.randn(4)
    torch.save({"own": own, "shared": torch.randn(4)}, f"{out}/{rank}.pt")
    # neither rank tears the group down while the other may still be connecting to it
    dist.barrier()
    dist.destroy_process_group()


def test_each_rank_draws_its_own_noise_and_the_shared_stream_stays_in_step(tmp_path):
    torch.multiprocessing.spawn(_draws, args=(tmp_path / "store", tmp_path), nprocs=2)
    zero, one = (torch.load(tmp_path / f"{r}.pt", weights_only=True) for r in range(2))
    assert not torch.equal(zero["own"], one["own"])
    torch.manual_seed(0)  # one process: the shared stream as if nothing had been drawn
    expected = torch.randn(4)
    torch.testing.assert_close(zero["shared"], expected, rtol=0, atol=0)
    torch.testing.assert_close(one["shared"], expected, rtol=0, atol=0)
    torch.manual_seed(0)
    with rank_random_stream():  # without a process group: the global stream itself
        torch.testing.assert_close(torch.randn(4), expected, rtol=0, atol=0)


def test_the_training_device_is_the_cpu_or_a_gpu_that_torch_sees():
    assert training_device("cpu") == torch.device("cpu")
    assert training_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match=r"train.device must be one of \(.*\), got 'gpu'"):
        training_device("gpu")
    # GPUs exchange the gradients over NCCL, the CPU control values go over gloo
    assert process_group_backend(torch.device("cpu")) == "gloo"
    assert process_group_backend(torch.device("cuda", 1)) == "cpu:gloo,cuda:nccl"


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_training_on_cuda_without_a_gpu_is_refused_before_anything_is_written(tmp_path):
    rows, meta = demonstrations(lengths=(30, 30))
    data = write_demonstrations(rows, meta, tmp_path / "data")
    refused = train(data, tmp_path / "out", 1, "train.steps=2", "train.device=cuda")
    assert refused.returncode != 0
    assert "train.device=cuda, but torch sees no CUDA device" in refused.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_a_run_on_a_gpu_takes_the_cpu_runs_steps_resumes_and_saves_on_the_cpu(tmp_path):
    rows, meta = demonstrations(lengths=(30, 40, 35))
    data = write_demonstrations(rows, meta, tmp_path / "data")
    cpu = train(data, tmp_path / "cpu", 1, "train.steps=6", "train.device=cpu")
    assert cpu.returncode == 0, cpu.stderr[-2000:]
    for steps in (3, 6):  # stopped at step 3, then resumed
        gpu = train(data, tmp_path / "gpu", 1, f"train.steps={steps}", "train.device=cuda")
        assert gpu.returncode == 0, gpu.stderr[-2000:]
    assert_trained_alike(tmp_path / "gpu", tmp_path / "cpu")
    state = torch.load(tmp_path / "gpu" / "autospeed" / "checkpoint.pt", weights_only=True)
    devices = {t.device.type for t in [*state["policy"].values(), state["cuda_rng"]]}
    assert devices == {"cpu"}  # loads on a machine without a GPU
    timing = json.loads((tmp_path / "gpu" / "autospeed" / "train_time.json").read_text())
    assert timing["device"].startswith("cuda") and timing["processes"] == 1


@pytest.mark.slow
@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs 2 GPUs")
def test_two_nccl_ranks_train_as_one_process_on_a_gpu(tmp_path):
    rows, meta = demonstrations(lengths=(30, 40, 35))
    data = write_demonstrations(rows, meta, tmp_path / "data")
    one = train(data, tmp_path / "one", 1, "train.steps=6", "train.device=cuda")
    assert one.returncode == 0, one.stderr[-2000:]
    two = train(data, tmp_path / "two", 2, "train.steps=6", "train.device=cuda")
    assert two.returncode == 0, two.stderr[-2000:]
    assert_trained_alike(tmp_path / "two", tmp_path / "one")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_a_rank_on_a_gpu_draws_its_noise_from_a_fork_of_the_gpus_generator(tmp_path):
    import torch.distributed as dist

    dist.init_process_group(
        "gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1
    )
    try:
        device = torch.device("cuda", torch.cuda.current_device())
        torch.manual_seed(0)
        expected = torch.randn(4, device=device)
        torch.manual_seed(0)
        with rank_random_stream(device):
            own = torch.randn(4, device=device)
        after = torch.randn(4, device=device)  # the GPU's generator as it was before the block
    finally:
        dist.destroy_process_group()
    assert not torch.equal(own, expected)
    torch.testing.assert_close(after, expected, rtol=0, atol=0)
