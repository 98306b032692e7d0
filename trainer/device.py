"""Where a training runs: the device, its number format, and the process group.

bfloat16 pays only where the hardware computes it: on CUDA, and on CPUs with AVX-512 or
AMX (1.5-2.7x float32 there). On an AVX2-only CPU oneDNN emulates it at a ninth of
float32's speed (docs/RESULTS.md), so the trainer detects it and never assumes.

Under ``torchrun`` each rank joins the process group (NCCL on CUDA, each rank on its own
GPU; gloo on CPUs) and trains a share of every epoch's batches in lockstep. On CUDA the
whole dataset moves to the GPU once (``Frames.to``; a 40-demonstration pick dataset is
about half a GiB of uint8 images), so no step copies from the host.
"""

from __future__ import annotations

import contextlib
import logging
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

log = logging.getLogger(__name__)


def native_bf16() -> bool:
    """Whether oneDNN computes bfloat16 on this CPU in hardware (AVX-512 or AMX on x86, the
    BF16 extension on ARM)."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def cpu_capability() -> str:
    """The CPU's vector instruction set as torch sees it (e.g. AVX2, AVX512)."""
    return str(torch.backends.cpu.get_cpu_capability())


@dataclass(frozen=True)
class Device:
    """The torch device a training runs on and whether it computes in bfloat16."""

    torch: torch.device
    bf16: bool

    @classmethod
    def resolve(cls, name: str, bf16: bool) -> Device:
        """``name`` (auto, cpu, cuda; auto: CUDA where there is one) with bfloat16 where
        asked for and native; under torchrun on CUDA, this rank's GPU."""
        if name == "cuda" and not torch.cuda.is_available():
            raise ValueError("device cuda: torch sees no CUDA device here")
        if name == "auto":
            name = "cuda" if torch.cuda.is_available() else "cpu"
        if name == "cuda":
            rank = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(rank)
            return cls(torch.device("cuda", rank), bf16 and torch.cuda.is_bf16_supported())
        return cls(torch.device("cpu"), bf16 and native_bf16())

    @property
    def kind(self) -> str:
        return self.torch.type

    def describe(self) -> str:
        """One line for the log and the checkpoint: device and number format."""
        where = (
            torch.cuda.get_device_name(self.torch)
            if self.kind == "cuda"
            else f"cpu ({cpu_capability()}, {torch.get_num_threads()} threads)"
        )
        return f"{where}, {'bfloat16 autocast' if self.bf16 else 'float32'}"

    def autocast(self) -> contextlib.AbstractContextManager:
        if not self.bf16:
            return contextlib.nullcontext()
        return torch.autocast(self.kind, dtype=torch.bfloat16)


def init_distributed() -> bool:
    """Join the process group torchrun describes in the environment, if any."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    if torch.cuda.is_available():  # each rank on its own GPU before NCCL starts
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(backend="nccl")
    else:
        dist.init_process_group(backend="gloo")
    return True


def rank_and_world() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def shard(items: list, rank: int, world: int) -> list:
    """This rank's share, the same count on every rank (DDP steps in lockstep)."""
    per = len(items) // world
    return items[rank * per : (rank + 1) * per] if world > 1 else items


def wrap(module: nn.Module, device: Device) -> nn.Module:
    """``module`` under DistributedDataParallel when there are several ranks."""
    _, world = rank_and_world()
    if world == 1:
        return module
    ids = [device.torch.index] if device.kind == "cuda" else None
    return nn.parallel.DistributedDataParallel(module, device_ids=ids)


def mean_across_ranks(value: float, device: Device) -> float:
    _, world = rank_and_world()
    if world == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=device.torch)
    dist.all_reduce(t)
    return float(t.item()) / world
