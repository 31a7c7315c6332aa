"""Seeds, devices and thread settings shared by every stage."""

from __future__ import annotations

import contextlib
import random
import re
import sys
import time
from typing import TYPE_CHECKING, Iterator

from twoxplat.cache import read_json, write_json
from twoxplat import console
from twoxplat.errors import OutOfMemoryError, UsageError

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


# ------------------------------------------------------------------------------------------------ memory
#: What a learned stage's process holds besides weights and activations: the Python and torch runtime, imported
#: libraries and allocator caches [measured: peak RSS of a process that only imports torch and builds a tiny net].
RUNTIME_OVERHEAD_BYTES = 384 * 2**20
#: What one CPU forward pass allocates beyond the tensors a memory model counts: thread pools, allocator arenas and
#: oneDNN scratch [measured: peak-RSS delta of the tiny DA3 presets, 18-27 MiB].
FORWARD_OVERHEAD_BYTES = 24 * 2**20


def available_memory(device: "torch.device") -> int | None:
    """Bytes still free for this process on ``device``: ``torch.cuda.mem_get_info`` on CUDA, ``MemAvailable``
    of ``/proc/meminfo`` on a Linux CPU; None when unknown (the memory guards are then skipped)."""
    if device.type == "cuda":
        import torch

        return int(torch.cuda.mem_get_info(device)[0])
    return _proc_bytes("/proc/meminfo", "MemAvailable")


def _proc_bytes(path: str, key: str) -> int | None:
    """The ``key: N kB`` line of a /proc file, in bytes; None when there is no such file or line."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def guard_memory(what: str, total: int, breakdown: str, need: int, available: int | None, device: "torch.device",
                 detail: str, remedy: str) -> None:
    """The memory guard of a forward pass: log its estimate, then refuse it when it cannot fit.

    Logs ``{what}: estimated peak memory {total} ({breakdown}) for ...; {available} available on {device}``;
    raises :class:`~twoxplat.errors.OutOfMemoryError` (exit 6) when the ``need`` bytes still to be allocated
    exceed ``available`` (:func:`available_memory`; None: unknown, nothing refused), naming ``detail`` and the
    ``remedy``. ``what`` is the expert's name and the work, e.g. ``"mvp: 6 views at 224x224"``.
    """
    expert, _, work = what.partition(": ")
    console.log(f"{expert}: estimated peak memory {format_bytes(total)} ({breakdown}) for {work}; "
                f"{format_bytes(available) if available is not None else 'unknown'} available on {device}")
    if available is not None and need > available:
        raise OutOfMemoryError(f"{what} need about {format_bytes(need)} more on {device} ({detail}) but only "
                               f"{format_bytes(available)} is available; {remedy}")


def reset_peak_rss() -> bool:
    """Reset this process's peak resident memory (Linux ``VmHWM``) to its current RSS, so that :func:`peak_rss`
    measures from now on (benchmarks and tests of the estimates); False where the kernel does not allow it."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_rss() -> int:
    """Peak resident memory of this process in bytes: ``VmHWM`` since the last :func:`reset_peak_rss`, else (no
    /proc) ``ru_maxrss`` over the process's life."""
    peak = _proc_bytes("/proc/self/status", "VmHWM")
    if peak is not None:
        return peak
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def format_bytes(num_bytes: float) -> str:
    """``'1.84 GiB'`` from a GiB up, else ``'307.0 MiB'``."""
    return f"{num_bytes / 2**30:.2f} GiB" if num_bytes >= 2**30 else f"{num_bytes / 2**20:.1f} MiB"


def precision_label(autocast_dtype: "torch.dtype | None") -> str:
    """``fp32`` or ``bf16 autocast``, for log lines."""
    return precision_name(autocast_dtype) + ("" if autocast_dtype is None else " autocast")


# ------------------------------------------------------------------------------------------------ throughput
#: Cache file of the measured rates (:mod:`twoxplat.cache`), keyed by :func:`machine_key`.
THROUGHPUT_CACHE = "throughput.json"
#: A network's FLOP rate as a share of the plain matmul rate, until a run of it on this machine has been timed
#: [measured on 2 CPU cores: DA3-small/base forwards at 224² to 504x378 ran at 0.85-1.3x the matmul rate, and
#: attention-heavy sizes at the low end; slightly pessimistic is the better error for a wait].
DEFAULT_EFFICIENCY = 0.8


def machine_key(device: "torch.device", autocast_dtype: "torch.dtype | None") -> str:
    """What a measured rate holds for: the processor (CPU model and torch threads, or the GPU's name), the torch
    version and the precision."""
    import platform

    import torch

    if device.type == "cuda":
        where = f"cuda {torch.cuda.get_device_name(device)}"
    else:
        model = platform.processor() or platform.machine()
        try:
            with open("/proc/cpuinfo") as f:
                model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
        except OSError:
            pass
        where = f"cpu {model} x{torch.get_num_threads()}"
    return f"{where} | torch {torch.__version__} | {precision_name(autocast_dtype)}"


def matmul_rate(device: "torch.device", autocast_dtype: "torch.dtype | None" = None) -> float:
    """FLOP/s of square matmuls on ``device`` in the precision the networks run in (fp32, or bf16 under autocast),
    measured once per :func:`machine_key` (about half a second) and cached."""
    import torch

    key = f"matmul | {machine_key(device, autocast_dtype)}"
    cache = read_json(THROUGHPUT_CACHE)
    if isinstance(cache.get(key), (int, float)) and cache[key] > 0:
        return float(cache[key])
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    precision = (torch.autocast(device.type, dtype=autocast_dtype) if autocast_dtype is not None
                 else contextlib.nullcontext())
    size, rate = 128, 0.0
    with torch.inference_mode(), precision:
        while True:  # grow the matrices until one product takes long enough to time (at most 4096²)
            a = torch.rand(size, size, device=device)
            (a @ a).sum().item()
            sync()
            start, count = time.perf_counter(), 0
            while (elapsed := time.perf_counter() - start) < 0.1:
                a @ a
                count += 1
                sync()
            rate = 2 * size**3 * count / elapsed
            if count < 8 or size >= 4096:
                break
            size *= 2
    cache[key] = rate
    write_json(THROUGHPUT_CACHE, cache)
    return rate


def expected_seconds(expert: str, flops: int, device: "torch.device",
                     autocast_dtype: "torch.dtype | None" = None) -> tuple[float, str]:
    """``(seconds, basis)``: how long ``flops`` of ``expert``'s forward should take here. The basis is the rate of
    the last timed run of that expert on this machine (:func:`record_rate`), else :func:`matmul_rate` times
    :data:`DEFAULT_EFFICIENCY`."""
    measured = read_json(THROUGHPUT_CACHE).get(f"{expert} | {machine_key(device, autocast_dtype)}")
    if isinstance(measured, (int, float)) and measured > 0:
        return flops / measured, f"{measured / 1e9:.3g} GFLOP/s, the rate of its last run on this machine"
    rate = matmul_rate(device, autocast_dtype) * DEFAULT_EFFICIENCY
    return flops / rate, f"{rate / 1e9:.3g} GFLOP/s, from a matmul rate measured on this machine"


#: Shorter passes are mostly fixed costs: their rate would mislead the next estimate, so it is not kept.
MIN_TIMED_S = 1.0


def record_rate(expert: str, flops: int, seconds: float, device: "torch.device",
                autocast_dtype: "torch.dtype | None" = None) -> None:
    """Remember the FLOP rate of a timed forward of ``expert`` (at least :data:`MIN_TIMED_S`), for the next
    :func:`expected_seconds`."""
    if seconds >= MIN_TIMED_S:
        cache = read_json(THROUGHPUT_CACHE)
        cache[f"{expert} | {machine_key(device, autocast_dtype)}"] = flops / seconds
        write_json(THROUGHPUT_CACHE, cache)


@contextlib.contextmanager
def timed_forward(expert: str, flops: int, device: "torch.device", autocast_dtype: "torch.dtype | None" = None
                  ) -> Iterator[None]:
    """Log how long a network pass of ``flops`` should take before it starts, and learn the rate from it.

    ``expert`` names the network and its size (e.g. ``"da3 da3-large"``): rates are kept per name.
    """
    seconds, basis = expected_seconds(expert, flops, device, autocast_dtype)
    console.log(f"{expert.split()[0]}: {flops / 1e12:.3g} TFLOP, expected to take about {format_duration(seconds)} "
                f"({basis})")
    start = time.perf_counter()
    yield
    record_rate(expert, flops, time.perf_counter() - start, device, autocast_dtype)


def format_duration(seconds: float) -> str:
    """``'45 s'``, ``'3 min 20 s'``, ``'1 h 05 min'``."""
    s = round(seconds)
    if s < 60:
        return f"{max(seconds, 0):.2g} s" if seconds < 10 else f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"
