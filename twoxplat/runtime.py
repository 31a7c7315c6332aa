"""Seeds, devices and thread settings shared by every stage."""

from __future__ import annotations

import random
import re
import sys
from typing import TYPE_CHECKING

from twoxplat.errors import UsageError

if TYPE_CHECKING:
    import torch

# torch and numpy are imported inside the functions so that `2xplat --help` starts fast.


def seed_everything(seed: int) -> None:
    """Seed Python and numpy, and torch's global generator when torch is loaded.

    Commands that never need torch (e.g. SfM poses) then skip its ~1.5 s start-up; stages that draw random numbers
    with torch seed their own generators from the same ``--seed``.
    """
    import numpy as np

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.manual_seed(seed)


_DEVICE_NAME = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check_device_name(device: str) -> None:
    """Refuse a ``--device`` that :func:`resolve_device` cannot understand, without importing torch (the classical
    stages need none) and without looking for CUDA."""
    if not _DEVICE_NAME.match(device):
        raise UsageError(f"--device {device}: expected auto, cpu, cuda or cuda:N")


def resolve_device(device: str = "auto") -> "torch.device":
    """``auto`` -> CUDA when available, else CPU; ``cpu``; ``cuda`` or ``cuda:N`` (must exist)."""
    check_device_name(device)
    import torch

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cpu":
        return torch.device("cpu")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise UsageError(f"--device {device}: no CUDA device is available (use --device cpu)")
        index, count = torch.device(device).index, torch.cuda.device_count()
        if index is not None and index >= count:
            raise UsageError(f"--device {device}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
    return torch.device(device)


PRECISIONS = ("auto", "fp32", "bf16")


def resolve_precision(precision: str, device: "torch.device | str") -> "torch.dtype | None":
    """The autocast dtype of the learned experts for ``--precision`` on ``device`` (None: no autocast, fp32).

    ``auto`` -> ``torch.bfloat16`` on CUDA (the official inference setting, ``use_amp``) and None (fp32) on every
    other device; ``fp32`` -> None; ``bf16`` -> ``torch.bfloat16`` on any device (CPU autocast included).
    Pure policy: it never touches CUDA, so it may be called for a device that this machine does not have.
    """
    import torch

    if precision not in PRECISIONS:
        raise UsageError(f"--precision {precision}: expected auto, fp32 or bf16")
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    return torch.bfloat16 if torch.device(device).type == "cuda" else None


def precision_name(autocast_dtype: "torch.dtype | None") -> str:
    """How a learned expert runs, for logs and records: ``fp32``, or ``bf16`` (autocast; the only other dtype
    that :func:`resolve_precision` gives)."""
    return "fp32" if autocast_dtype is None else "bf16"
