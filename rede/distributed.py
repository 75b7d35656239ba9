"""Data-parallel training plumbing: the torchrun environment, the process group, collectives.

``rede train`` runs as one process, or as ``N`` processes started by ``torchrun``, which sets
``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT`` in each one:

    torchrun --standalone --nproc_per_node=N -m rede.cli train --data DIR --out RUN ...

:func:`process_group` reads that environment (:func:`launch_env`), picks the device of the
process (``cuda:LOCAL_RANK`` on a GPU machine, else the CPU) and the backend (``nccl`` for
CUDA, ``gloo`` for the CPU; ``backend`` overrides it), initialises the default process group
and yields a :class:`Dist` - the rank, the world size, the device and the few collectives
training needs.  Without a torchrun environment (or with ``WORLD_SIZE=1``) it yields a
one-process :class:`Dist` whose collectives return their input: single-process code paths do
not change.

:class:`ShardSampler` is a ``DistributedSampler`` whose epoch permutation is the one a
one-process ``DataLoader(shuffle=True, generator=torch.Generator().manual_seed(s))`` draws
for the same seed ``s``; rank ``r`` takes positions ``r, r + N, r + 2N, ...``.  With a per-process
batch of ``B / N`` the union of the ranks' ``k``-th batches is the one-process run's ``k``-th
batch of ``B``: the same configuration sees the same samples per step whatever ``N``.
"""
from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import torch
from torch.utils.data import DistributedSampler

from rede.core.errors import UserError

BACKENDS = ("auto", "gloo", "nccl")
ENV_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")


class DistributedError(UserError):
    """The launch environment or a distributed option is inconsistent (names the variable)."""


@dataclass(frozen=True)
class LaunchEnv:
    """What torchrun tells a process about itself."""
    rank: int
    world_size: int
    local_rank: int


def launch_env(environ: Mapping[str, str] | None = None) -> LaunchEnv | None:
    """``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` of ``environ`` (default ``os.environ``) ->
    :class:`LaunchEnv`, or None when ``WORLD_SIZE`` is not set (a plain process).

    ``LOCAL_RANK`` defaults to ``RANK``; malformed or inconsistent values raise
    :class:`DistributedError`.
    """
    env = os.environ if environ is None else environ
    if "WORLD_SIZE" not in env:
        return None
    try:
        world = int(env["WORLD_SIZE"])
        rank = int(env.get("RANK", "0"))
        local = int(env.get("LOCAL_RANK", str(rank)))
    except ValueError:
        raise DistributedError("malformed torchrun environment: RANK, WORLD_SIZE and "
                               "LOCAL_RANK must be integers, got " + ", ".join(
                                   f"{k}={env.get(k)!r}" for k in ENV_VARS)) from None
    if world < 1 or not 0 <= rank < world or local < 0:
        raise DistributedError(f"inconsistent torchrun environment: RANK={rank}, "
                               f"WORLD_SIZE={world}, LOCAL_RANK={local}")
    return LaunchEnv(rank, world, local)


def default_backend(device: torch.device | str) -> str:
    """``nccl`` for a CUDA device, ``gloo`` otherwise."""
    return "nccl" if torch.device(device).type == "cuda" else "gloo"


def process_device(name: str, local_rank: int = 0, distributed: bool = False) -> torch.device:
    """The device of this process for the train option ``device`` (auto, cpu, cuda, cuda:N).

    Under torchrun ``auto`` and ``cuda`` mean ``cuda:LOCAL_RANK`` (one GPU per process); an
    explicit ``cuda:N`` is kept.
    """
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise DistributedError(f"device {name!r} asked for, but CUDA is not available")
        if name == "cuda":
            if distributed and local_rank >= torch.cuda.device_count():
                raise DistributedError(f"LOCAL_RANK={local_rank} but only "
                                       f"{torch.cuda.device_count()} GPUs are visible; start "
                                       f"at most that many processes per node")
            return torch.device("cuda", local_rank if distributed else 0)
    return torch.device(name)


@dataclass(frozen=True)
class Dist:
    """This process's place in the job and the collectives training uses.

    ``world_size == 1``: one process, every collective returns its input unchanged.
    """
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that logs, prints and writes files."""
        return self.rank == 0

    @property
    def comm_device(self) -> torch.device:
        """Where collective tensors live (NCCL wants them on the GPU)."""
        return self.device if self.backend == "nccl" else torch.device("cpu")

    def all_reduce_sum(self, values: Sequence[float]) -> list[float]:
        """Element-wise sums over the processes of ``values`` (float64)."""
        if not self.enabled:
            return [float(v) for v in values]
        import torch.distributed as dist

        t = torch.tensor([float(v) for v in values], dtype=torch.float64,
                         device=self.comm_device)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return t.cpu().tolist()

    def all_true(self, flag: bool) -> bool:
        """Whether ``flag`` holds in every process (a collective decision)."""
        if not self.enabled:
            return bool(flag)
        import torch.distributed as dist

        t = torch.tensor([1 if flag else 0], dtype=torch.int32, device=self.comm_device)
        dist.all_reduce(t, op=dist.ReduceOp.MIN)
        return bool(t.item())

    def all_gather_object(self, obj) -> list:
        """``[obj of rank 0, obj of rank 1, ...]`` (picklable objects)."""
        if not self.enabled:
            return [obj]
        import torch.distributed as dist

        out = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def broadcast_buffers(self, module: torch.nn.Module) -> None:
        """Copy rank 0's buffers (BatchNorm running statistics) into every process."""
        if not self.enabled:
            return
        import torch.distributed as dist

        for buf in module.buffers():
            if self.backend == "nccl" or buf.device.type == "cpu":
                dist.broadcast(buf.data, src=0)
            else:                               # gloo with CUDA tensors: go through the CPU
                tmp = buf.data.cpu()
                dist.broadcast(tmp, src=0)
                buf.data.copy_(tmp)

    def barrier(self) -> None:
        if self.enabled:
            import torch.distributed as dist

            if self.backend == "nccl":
                dist.barrier(device_ids=[self.device.index])
            else:
                dist.barrier()

    def wrap(self, model: torch.nn.Module, sync_batchnorm: bool = True,
             find_unused_parameters: bool = True) -> torch.nn.Module:
        """``DistributedDataParallel(model)`` when there are several processes, else ``model``.

        ``sync_batchnorm``: on CUDA, BatchNorm statistics over the global batch
        (``SyncBatchNorm``; PyTorch has no CPU version, so on the CPU each process normalises
        over its own part of the batch).  ``find_unused_parameters``: needed when some
        parameters get no gradient in a step (REDE's confidence head before the pose loss).
        """
        if not self.enabled:
            return model
        from torch.nn.parallel import DistributedDataParallel

        if sync_batchnorm and self.device.type == "cuda":
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        ids = [self.device.index] if self.device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=ids, output_device=None if ids is None
                                       else ids[0], find_unused_parameters=find_unused_parameters)


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The module inside a ``DistributedDataParallel`` wrapper (or ``model`` itself)."""
    return getattr(model, "module", model)


@contextlib.contextmanager
def process_group(backend: str = "auto", device: str = "auto",
                  environ: Mapping[str, str] | None = None) -> Iterator[Dist]:
    """The :class:`Dist` of this process; initialises (and finally destroys) the default
    process group when torchrun started several processes.

    ``backend``: auto (``nccl`` on CUDA, else ``gloo``), gloo or nccl.  ``device``: the train
    option (auto, cpu, cuda, cuda:N; see :func:`process_device`).  A process group that the
    caller initialised already is used as it is and left alone.
    """
    import torch.distributed as dist

    if backend not in BACKENDS:
        raise DistributedError(f"distributed backend must be one of {BACKENDS}, got {backend!r}")
    if dist.is_available() and dist.is_initialized():
        rank, world = dist.get_rank(), dist.get_world_size()
        env = launch_env(environ)
        local = env.local_rank if env is not None else rank
        dev = process_device(device, local, world > 1)
        yield Dist(rank, world, local, dev, dist.get_backend())
        return
    env = launch_env(environ)
    if env is None or env.world_size == 1:
        yield Dist(device=process_device(device))
        return
    if not dist.is_available():
        raise DistributedError("this PyTorch build has no torch.distributed")
    dev = process_device(device, env.local_rank, True)
    name = default_backend(dev) if backend == "auto" else backend
    if name == "nccl" and dev.type != "cuda":
        raise DistributedError("backend 'nccl' needs CUDA devices; use gloo on the CPU")
    kwargs = {}
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
        if name == "nccl":
            kwargs["device_id"] = dev
    dist.init_process_group(name, init_method="env://", rank=env.rank,
                            world_size=env.world_size, **kwargs)
    try:
        yield Dist(env.rank, env.world_size, env.local_rank, dev, name)
    finally:
        dist.destroy_process_group()


class ShardSampler(DistributedSampler):
    """This rank's share of an epoch permutation drawn as a one-process shuffling
    ``DataLoader`` draws it (see the module docstring).

    ``seed_of_epoch(epoch)`` -> the generator seed of that epoch; call :meth:`set_epoch`
    before each epoch.  Without ``drop_last`` the permutation is padded (by repeating its
    start) to a multiple of ``num_replicas``, as ``DistributedSampler`` does.

    ``weights`` (len(dataset),) non-negative, or None: instead of a permutation, each epoch
    draws len(dataset) indices with replacement, index i with probability proportional to
    ``weights[i]`` (oversampling some samples, e.g. the objects that train slowest); the
    draw comes from the same generator, so every rank deals out the same order.
    """

    def __init__(self, dataset, num_replicas: int, rank: int,
                 seed_of_epoch: Callable[[int], int], drop_last: bool = False,
                 weights: Sequence[float] | None = None):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True,
                         drop_last=drop_last)
        self.seed_of_epoch = seed_of_epoch
        self.weights = None
        if weights is not None:
            w = torch.as_tensor(weights, dtype=torch.float64)
            if w.shape != (len(dataset),) or not bool(torch.isfinite(w).all()) \
                    or bool((w < 0).any()) or not float(w.sum()) > 0:
                raise DistributedError(f"sampler weights must be {len(dataset)} finite values "
                                       f">= 0 with a positive sum, got shape {tuple(w.shape)}")
            self.weights = w

    def __iter__(self):
        n = len(self.dataset)
        g = torch.Generator().manual_seed(int(self.seed_of_epoch(self.epoch)))
        # A shuffling DataLoader first draws its workers' base seed from its generator, then
        # its RandomSampler draws the permutation from the same generator.
        torch.empty((), dtype=torch.int64).random_(generator=g)
        if self.weights is None:
            order = torch.randperm(n, generator=g).tolist()
        else:
            order = torch.multinomial(self.weights, n, replacement=True, generator=g).tolist()
        if self.drop_last:
            order = order[:self.total_size]
        elif self.total_size > n:
            pad = self.total_size - n
            order += (order * math.ceil(pad / n))[:pad]
        return iter(order[self.rank:self.total_size:self.num_replicas])
