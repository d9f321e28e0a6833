"""Numeric precision of training and embedding: bf16 autocast where the hardware has bf16 matrix
units, fp32 elsewhere.

On a CPU with Intel AMX (``amx_bf16``, Sapphire Rapids and later) bf16 convolutions and matrix
products run several times faster than fp32; on a CPU without bf16 units (an AVX2-only EPYC, say)
bf16 autocast is emulated and far *slower* than fp32. So the choice must follow the machine:
``"auto"`` picks bf16 only where it has the units (:func:`bf16_is_fast`), and ``"fp32"`` /
``"bf16"`` (or ``$MMN_PRECISION``) override it. ``benchmarks/bench_precision.py`` prints both
throughputs on the machine at hand.

Under bf16 autocast the convolutions and linear layers compute in bf16 with fp32 weights; the
loss, the optimiser and the stored weights stay fp32 (:func:`autocast`).

Example:
    >>> from mmn.precision import autocast, resolve_precision
    >>> precision = resolve_precision("auto", "cpu")       # "bf16" on AMX CPUs, else "fp32"
    >>> with autocast(precision, "cpu"):                    # doctest: +SKIP
    ...     descriptors = model.image_branch(x)
"""

from __future__ import annotations

import contextlib
import os
from functools import lru_cache
from pathlib import Path

from .errors import ConfigError

#: What a precision option may say; "auto" resolves to one of the other two.
PRECISIONS = ("auto", "fp32", "bf16")


@lru_cache(maxsize=None)
def cpu_flags() -> frozenset:
    """The CPU's feature flags from ``/proc/cpuinfo`` (empty where there is none, e.g. macOS)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def bf16_is_fast(device="cpu") -> bool:
    """Whether bf16 autocast pays on ``device``: a CPU with AMX bf16 units, or a CUDA GPU with
    bf16 support."""
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    return "amx_bf16" in cpu_flags()


def resolve_precision(precision: str | None = "auto", device="cpu") -> str:
    """``"fp32"`` or ``"bf16"`` for ``precision`` on ``device``: ``"auto"`` (or None) follows
    ``$MMN_PRECISION`` when set, else :func:`bf16_is_fast`.

    Raises:
        ConfigError: an unknown precision.
    """
    if precision is None:
        precision = "auto"
    if precision == "auto":
        precision = os.environ.get("MMN_PRECISION", "auto") or "auto"
    if precision not in PRECISIONS:
        raise ConfigError(f"unknown precision {precision!r}; choose from {PRECISIONS}")
    if precision == "auto":
        return "bf16" if bf16_is_fast(device) else "fp32"
    return precision


def autocast(precision: str, device="cpu"):
    """A context that runs ``torch.autocast`` in bf16 for ``precision == "bf16"`` (resolved, not
    "auto"), else does nothing."""
    import torch

    if precision == "fp32":
        return contextlib.nullcontext()
    if precision != "bf16":
        raise ConfigError(f"autocast needs a resolved precision (fp32 or bf16), got {precision!r}")
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
