"""Data-parallel training over several processes, as DistributedDataParallel
does it: every rank starts from rank 0's weights, computes the loss of its
share of the global batch, and the gradients are averaged across ranks
before each optimizer step, so every rank holds the same model throughout.

    torchrun --nproc_per_node 2 -m train.model.stage2.vae_train --config smoke ...

Launched by `torchrun` (WORLD_SIZE > 1 in the environment) a trainer joins
the process group over gloo, the backend for CPU tensors (the trainers run
on CPU; NCCL would need them on CUDA, which they are not); launched plainly
it is one process and nothing here does anything. The gradients are averaged here, after `backward`, rather than
by wrapping the model in `torch.nn.parallel.DistributedDataParallel`:
the trainers call submodules directly (`s2.unet(...)`,
`model.decoder.draw(...)`, `model.decode(...)`), which a DDP wrapper's
hooks would not see. The arithmetic is the same (a mean over ranks of
each parameter's gradient, in one flat buffer).

The batch: every rank draws the same global batch (the data RNGs are
seeded alike and advance alike: each rank draws every random number of the
global batch) and keeps its rows (`shard`), so N processes see what one
process sees. Only rank 0 writes checkpoints, loss.csv, logs and the
exported weights (`is_main`).
"""

from __future__ import annotations

import contextlib
import datetime
import os

import torch
from torch import distributed as dist


def world() -> int:
    """The number of processes (1 when not launched by torchrun)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def is_main() -> bool:
    """True on the rank that writes files (and the only one without torchrun)."""
    return rank() == 0


def init() -> int:
    """Joins the process group when launched with WORLD_SIZE > 1; returns the
    world size. Idempotent."""
    n = int(os.environ.get("WORLD_SIZE", "1"))
    if n > 1 and not dist.is_initialized():
        dist.init_process_group("gloo", timeout=datetime.timedelta(hours=2))
    return world()


def close() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def local_batch(batch: int) -> int:
    """This rank's share of a global batch (which the ranks must split evenly)."""
    n = world()
    if batch % n:
        raise SystemExit(f"the global batch {batch} does not split evenly over {n} processes")
    return batch // n


def shard(x):
    """This rank's rows of a global batch (numpy array, tensor or list; None
    stays None): the r-th of `world()` equal contiguous slices of the first
    dimension."""
    n = world()
    if n == 1 or x is None:
        return x
    b = len(x)
    k = local_batch(b)
    r = rank()
    return x[r * k:(r + 1) * k]


def randn_like(x: torch.Tensor, batch: int) -> torch.Tensor:
    """`torch.randn_like(x)` for all `batch` rows of the global batch, x
    being this rank's rows: drawn in x's memory layout (a convolution's
    output may be channels-last, and the draw follows the layout), so one
    process draws exactly what `torch.randn_like(x)` draws. Keep this
    rank's rows with `shard`."""
    like = torch.empty_like(x)
    if like.shape[0] != batch:
        order = sorted(range(x.dim()), key=lambda d: like.stride(d))  # innermost first
        shape, strides, s = (batch, *x.shape[1:]), [0] * x.dim(), 1
        for d in order:
            strides[d] = s
            s *= shape[d]
        like = torch.empty_strided(shape, strides, dtype=x.dtype)
    return like.normal_()


def broadcast_parameters(module: torch.nn.Module) -> None:
    """Rank 0's parameters and buffers on every rank (DDP does so when it wraps a model)."""
    if world() == 1:
        return
    with torch.no_grad():
        for t in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(t.data, 0)


def average_gradients(params) -> None:
    """Each parameter's gradient averaged over the ranks, in one flat buffer.
    A parameter with no gradient on some ranks counts as zero there; one
    with none on every rank keeps None (the optimizer skips it, as in one
    process)."""
    n = world()
    if n == 1:
        return
    params = [p for p in params if p.requires_grad]
    has = torch.tensor([p.grad is not None for p in params], dtype=torch.float32)
    dist.all_reduce(has, op=dist.ReduceOp.MAX)
    live = [p for p, h in zip(params, has.tolist()) if h]
    for p in live:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    if not live:
        return
    flat = torch.cat([p.grad.reshape(-1) for p in live])
    dist.all_reduce(flat)
    flat /= n
    i = 0
    for p in live:
        k = p.grad.numel()
        p.grad.copy_(flat[i:i + k].view_as(p.grad))
        i += k


def mean(x: torch.Tensor) -> torch.Tensor:
    """The mean over ranks of a tensor (a detached copy; for logging and for
    statistics every rank needs, like a norm of gradients)."""
    if world() == 1:
        return x
    y = x.detach().clone()
    dist.all_reduce(y)
    return y / world()


class _Gather(torch.autograd.Function):
    """all_gather along dim 0 whose backward hands each rank the sum over
    ranks of the gradient at its rows (every rank computes the same loss
    of the gathered tensor, so averaging the parameter gradients after it
    gives the one-process gradient)."""

    @staticmethod
    def forward(ctx, x):
        parts = [torch.empty_like(x) for _ in range(world())]
        dist.all_gather(parts, x.contiguous())
        return torch.cat(parts, 0)

    @staticmethod
    def backward(ctx, g):
        g = g.contiguous().clone()
        dist.all_reduce(g)
        k = g.shape[0] // world()
        return g[rank() * k:(rank() + 1) * k]


def gather(x: torch.Tensor) -> torch.Tensor:
    """Every rank's rows of x, in rank order (the global batch), with gradients."""
    return x if world() == 1 else _Gather.apply(x)


@contextlib.contextmanager
def rank_zero_first():
    """Rank 0 runs the block first (filling a cache on disk), the others after it
    (reading it), so they do not write the same file at once."""
    if world() > 1 and not is_main():
        dist.barrier()
    try:
        yield
    finally:
        if world() > 1 and is_main():
            dist.barrier()


def run(main) -> int:
    """`main()` of a trainer, then the process group closed (all ranks
    wait for rank 0's export and evaluation)."""
    try:
        return main()
    finally:
        close()
