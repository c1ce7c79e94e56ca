"""Training precision: float32, or bfloat16 autocast of the forward pass.

`bf16` runs the forward pass under `torch.autocast(dtype=torch.bfloat16)`: convolutions and
linear layers compute in bfloat16 (on CPUs with AVX512-BF16 or AMX, and on GPUs from Ampere on,
at two or more times the float32 matmul rate), while the weights, their gradients, the optimizer
state and the loss stay float32 ("master weights"), so a checkpoint is a float32 checkpoint and
`train eval` or `plan` use it like any other. `auto` picks bf16 where the hardware runs it
natively: `torch.cuda.is_bf16_supported()` on CUDA; on CPU the `amx_bf16` or `avx512_bf16` flag of
/proc/cpuinfo, or torch's own CPU capability (`torch.backends.cpu.get_cpu_capability()`)
naming AMX or AVX512_BF16. Elsewhere bf16 is emulated and slower than float32, so auto keeps fp32.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import torch

PRECISIONS = ("fp32", "bf16", "auto")
CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> set[str]:
    """The CPU feature flags of the first processor in `cpuinfo` (empty where unreadable)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            return set(line.split(":", 1)[1].split())
    return set()


def cpu_supports_bf16(flags: set[str] | None = None, capability: str | None = None) -> bool:
    """Whether this CPU computes bfloat16 natively (AMX or AVX512-BF16)."""
    flags = cpu_flags() if flags is None else flags
    capability = torch.backends.cpu.get_cpu_capability() if capability is None else capability
    return bool(flags & set(CPU_BF16_FLAGS)) or capability in ("AVX512_BF16", "AMX")


def bf16_supported(device: torch.device) -> bool:
    """Whether `device` runs bfloat16 natively (see the module docstring)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return device.type == "cpu" and cpu_supports_bf16()


def resolve_precision(precision: str, device: torch.device) -> str:
    """"fp32" or "bf16" for `precision` (fp32 | bf16 | auto) on `device`."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: choose one of {', '.join(PRECISIONS)}.")
    if precision == "auto":
        return "bf16" if bf16_supported(device) else "fp32"
    return precision


def autocast(device: torch.device, precision: str):
    """The context of a forward pass in `precision` (resolved: fp32 | bf16) on `device`."""
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()
