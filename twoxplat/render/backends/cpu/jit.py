"""numba set-up for every numba kernel of the project, and the first-run compile notice.

Import ``njit`` and ``prange`` from here, never from numba directly: numba reads ``NUMBA_CACHE_DIR`` and
``NUMBA_CPU_FEATURES`` once, when it is first imported, so this module sets them first (the cache goes to
:func:`twoxplat.cache.cache_dir` ``("numba")`` because the source tree may be read-only).

numba's cache is keyed on the source file of each kernel only: editing a helper or constant that kernels of other
files inline (:mod:`.common`, :mod:`.lanes`) leaves their cached versions stale. After such an edit, empty
:func:`kernel_cache_dir` (or touch the kernel modules).
"""

from __future__ import annotations

import os
from pathlib import Path

from twoxplat.cache import cache_dir

__all__ = ["njit", "prange", "numba", "kernel_cache_dir", "uncached_kernels", "announce_compilation", "compile_state"]


def _wide_vector_features() -> str | None:
    """The host's CPU features with LLVM's 256-bit preference lifted, on AVX-512 machines (else None).

    The kernels' lane loops are exactly 16 float32 wide: one 512-bit register instead of two 256-bit ones. LLVM
    prefers 256-bit vectors on Intel cores by default; lifting that makes the compositing kernels about 20 % cheaper
    (measured on a Xeon with AVX-512, same results). Set NUMBA_CPU_FEATURES yourself to choose otherwise.
    """
    try:
        import llvmlite.binding as llvm

        features = llvm.get_host_cpu_features().flatten()
    except Exception:  # noqa: BLE001 - llvmlite cannot query every host; keep numba's default
        return None
    return f"{features},-prefer-256-bit" if "+avx512f" in features.split(",") else None


# numba reads NUMBA_CACHE_DIR and NUMBA_CPU_FEATURES when it is imported; the source tree may be read-only.
if not os.environ.get("NUMBA_CACHE_DIR"):
    os.environ["NUMBA_CACHE_DIR"] = str(cache_dir("numba"))
if not os.environ.get("NUMBA_CPU_FEATURES") and (_features := _wide_vector_features()):
    os.environ["NUMBA_CPU_FEATURES"] = _features

import numba  # noqa: E402
from numba import njit, prange  # noqa: E402

if not numba.config.CACHE_DIR:  # numba was imported before the variables were set
    numba.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
if numba.config.CPU_FEATURES is None and os.environ.get("NUMBA_CPU_FEATURES"):
    numba.config.CPU_FEATURES = os.environ["NUMBA_CPU_FEATURES"]  # used from the next compilation on


# ------------------------------------------------------------------------------------ first-run compile
#: Measured cold compile of every kernel on a 2-core machine (seconds); said, not enforced.
_COLD_COMPILE_S = 60
#: Whether this process gave the compile notice (a test resets it).
compile_state = {"announced": False}


def kernel_cache_dir() -> Path:
    """Where numba caches the compiled kernels (``$NUMBA_CACHE_DIR``, default ``~/.cache/twoxplat/numba``)."""
    return Path(numba.config.CACHE_DIR)


def uncached_kernels(*kernels) -> list[str]:
    """Names of the numba ``kernels`` that their next call compiles: none of their versions is loaded in this
    process and numba's cache holds no entry for them on this machine."""
    names = []
    for kernel in kernels:
        cache_file = getattr(getattr(kernel, "_cache", None), "_cache_file", None)
        # numba's index is empty when missing, or stale (it was written for another version of the source)
        if not kernel.overloads and cache_file is not None and not cache_file._load_index():
            names.append(kernel.__name__)
    return names


def announce_compilation(*kernels) -> None:
    """Say once per process that the CPU kernels are being compiled when the ``kernels`` about to run are not
    cached yet (the first run after installing takes about a minute more; later runs load them from
    :func:`kernel_cache_dir`)."""
    if compile_state["announced"] or not uncached_kernels(*kernels):
        return
    compile_state["announced"] = True
    from twoxplat import console

    console.log(f"compiling CPU kernels, once: ~{_COLD_COMPILE_S} s (cached in {kernel_cache_dir()})")
