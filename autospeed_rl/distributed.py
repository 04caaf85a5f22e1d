"""Data-parallel training under ``torchrun``: the process group and each rank's share of a batch.

``torchrun --nproc_per_node=N recipes/train.py ...`` starts N copies of the training script;
each joins the process group (:func:`init_distributed`), draws the same global batch of
indices (the same seed on every rank) and trains on its share of it
(:class:`ShardSampler`), drawing its own noise for it (:func:`rank_random_stream`), and
:class:`~torch.nn.parallel.DistributedDataParallel` averages the gradients. A deterministic
loss (the regression head) then takes the step one process takes on the whole batch (the
loss is a mean over samples); a sampling one takes it in distribution, its draws being
other ones. Rank 0 writes the logs and checkpoints.

On CUDA (:func:`training_device`) each rank trains on the GPU of its ``LOCAL_RANK`` and the
gradients go over NCCL; the few control values (:func:`any_rank`, :func:`mean_over_ranks`,
the barriers) are CPU tensors and go over gloo, in the same process group
(:func:`process_group_backend`).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torchrl.data import RandomSampler
from torchrl.data.replay_buffers.storages import Storage

__all__ = [
    "DEVICE_CHOICES",
    "ShardSampler",
    "any_rank",
    "data_parallel",
    "init_distributed",
    "mean_over_ranks",
    "process_group_backend",
    "rank_random_stream",
    "rank_zero_first",
    "training_device",
]

#: ``train.device``: ``auto`` is ``cuda`` when torch sees a GPU, else ``cpu``.
DEVICE_CHOICES = ("auto", "cpu", "cuda")


def training_device(choice: str) -> torch.device:
    """The device this process trains on, for ``train.device=choice``.

    ``cuda`` is, under torchrun, the GPU of this process's ``LOCAL_RANK`` (one GPU per
    process, as NCCL requires), else the current CUDA device; it becomes the current device.
    ``auto`` is ``cuda`` when ``torch.cuda.is_available()``, else ``cpu``.

    Raises:
        ValueError: ``choice`` is not one of :data:`DEVICE_CHOICES`, ``cuda`` is asked for
            and torch sees no GPU, or ``LOCAL_RANK`` names a GPU that is not there.
    """
    if choice not in DEVICE_CHOICES:
        raise ValueError(f"train.device must be one of {DEVICE_CHOICES}, got {choice!r}.")
    if choice == "cpu" or (choice == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError(
            "train.device=cuda, but torch sees no CUDA device (a CPU build of torch, or no "
            "GPU visible to this process): use train.device=cpu or auto."
        )
    if dist.is_torchelastic_launched():
        index, count = int(os.environ["LOCAL_RANK"]), torch.cuda.device_count()
        if index >= count:
            raise ValueError(
                f"train.device=cuda: this process has LOCAL_RANK={index}, but {count} CUDA "
                f"device(s) are visible: start at most {count} processes per node "
                "(torchrun --nproc_per_node)."
            )
        torch.cuda.set_device(index)
    return torch.device("cuda", torch.cuda.current_device())


def process_group_backend(device: torch.device) -> str:
    """The process group's backend for ranks training on ``device``: ``gloo`` on CPU;
    ``cpu:gloo,cuda:nccl`` on CUDA (the gradients over NCCL, the CPU control values over
    gloo)."""
    return "cpu:gloo,cuda:nccl" if device.type == "cuda" else "gloo"


def init_distributed(device: torch.device) -> tuple[int, int]:
    """``(rank, world_size)``: joins torchrun's process group, for ranks training on
    ``device`` (:func:`process_group_backend`), when torchrun started this process; else
    ``(0, 1)`` and nothing is joined."""
    if not dist.is_torchelastic_launched():
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group(process_group_backend(device))
    return dist.get_rank(), dist.get_world_size()


def data_parallel(loss: torch.nn.Module, device: torch.device) -> DistributedDataParallel:
    """``loss`` (a module returning a TensorDict of loss terms and metrics, its parameters
    on ``device``) under DDP.

    Its forward returns the terms as a dict. ``find_unused_parameters``: a stage of the
    schedule may leave parameters out (the follow stage trains no ratio head), and DDP
    finds the graph's outputs in a dict (not in a TensorDict) to tell which.
    """
    # no buffer broadcast: the loss's buffers are constants or each rank's own (a score
    # cache of the rows that rank sampled; a trainable batch norm's running statistics, of
    # that rank's shards, rank 0's being saved), never rank 0's to copy
    return DistributedDataParallel(
        _LossTerms(loss),
        device_ids=[device.index] if device.type == "cuda" else None,
        find_unused_parameters=True,
        broadcast_buffers=False,
    )


class _LossTerms(torch.nn.Module):
    def __init__(self, loss: torch.nn.Module) -> None:
        super().__init__()
        self.loss = loss

    def forward(self, batch):
        return dict(self.loss(batch).items())


@contextlib.contextmanager
def rank_zero_first() -> Iterator[None]:
    """Runs the block on rank 0 before the other ranks (which then read what it wrote:
    demonstrations it collected, say); a plain block without a process group."""
    joined = dist.is_initialized()
    if joined and dist.get_rank() > 0:
        dist.barrier()
    yield
    if joined and dist.get_rank() == 0:
        dist.barrier()


class ShardSampler(RandomSampler):
    """:class:`~torchrl.data.RandomSampler`'s draw of the whole batch, of which this rank keeps
    its share: rows ``[rank b, (rank + 1) b)`` of the ``world_size b`` indices drawn.

    Every rank draws the same indices (torch's global generator, seeded alike), so the ranks'
    shares together are the batch one process would sample; the replay buffer's
    ``batch_size`` is the share ``b``.

    Args:
        rank: this process's rank.
        world_size: the number of ranks.
    """

    def __init__(self, rank: int, world_size: int) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"need 0 <= rank < world_size, got rank={rank}, {world_size}.")
        super().__init__()
        self.rank, self.world_size = rank, world_size

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        index, info = super().sample(storage, batch_size * self.world_size)
        return index[self.rank * batch_size : (self.rank + 1) * batch_size], info


@contextlib.contextmanager
def rank_random_stream(device: torch.device | None = None) -> Iterator[None]:
    """Draws the block's random numbers (noise, dropout) from this rank's own stream.

    Every rank keeps torch's global generator in step with the others, so that they sample
    one global batch; the loss's draws must differ between ranks instead (each rank's share
    its own noise, as one process would draw it). The block runs on a fork of the global
    generator seeded from it and the rank, and the global generator is left as it was; on a
    CUDA ``device`` (whose draws come from that GPU's own generator) its generator is forked
    and reseeded alike. Without a process group the block runs as is, on the global
    generators.
    """
    if not dist.is_initialized():
        yield
        return
    on_cuda = device is not None and device.type == "cuda"
    with torch.random.fork_rng(devices=[device] if on_cuda else [], device_type="cuda"):
        shared = int(torch.randint(2**62, ()))  # the same on every rank
        torch.manual_seed(shared + dist.get_rank())
        yield


def any_rank(flag: bool) -> bool:
    """Whether ``flag`` holds on any rank (every rank must call it); ``flag`` alone without
    a process group."""
    if not dist.is_initialized():
        return flag
    value = torch.tensor(float(flag))
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value)


def mean_over_ranks(values: dict[str, float]) -> dict[str, float]:
    """Each value averaged over the ranks (every rank must call it with the same keys):
    a mean over equal shares is the mean over the whole batch."""
    if not dist.is_initialized():
        return values
    stacked = torch.tensor(list(values.values()), dtype=torch.float64)
    dist.all_reduce(stacked)
    return dict(zip(values, (stacked / dist.get_world_size()).tolist(), strict=True))
