"""Rasteriser backends by name: each is one module here whose ``BACKEND`` implements :class:`~.base.Backend`.

Adding a backend: a module ``twoxplat/render/backends/NAME.py`` (or a package) defining ``BACKEND``, and one line in
:data:`REGISTRY`; ``--backend`` and :func:`twoxplat.render.rasterization` then accept ``NAME``.
"""

from __future__ import annotations

import importlib

from twoxplat.render.backends.base import Backend

#: name -> module of this package that defines ``BACKEND``. Imported on first use: numba and gsplat load only when
#: a render needs them.
REGISTRY = {
    "cpu": "cpu",  # numba kernels with hand-written backward passes
    "gsplat": "gsplat",  # gsplat's CUDA kernels (optional dependency)
    "reference": "reference",  # dense pure-torch oracle for tests
}
#: What ``backend="auto"`` tries, in order: the first that can render on the tensors' device (cpu, last, never refuses).
AUTO_ORDER = ("gsplat", "cpu")


def get_backend(name: str) -> Backend:
    """The backend registered as ``name`` (a key of :data:`REGISTRY`)."""
    return importlib.import_module(f"{__name__}.{REGISTRY[name]}").BACKEND
