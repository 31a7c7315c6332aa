"""Differentiable Gaussian rasterisation (gsplat 1.5 compatible) and scene rendering.

:mod:`.api` holds the gsplat-compatible :func:`rasterization`, which picks a backend by name from
:mod:`.backends` (``cpu``: numba; ``gsplat``: CUDA; ``reference``: the dense torch oracle for tests);
:mod:`.projection` the torch projection and SH colours that define the conventions; :mod:`.scene`
:func:`render_gaussians`, which renders a :class:`~twoxplat.gaussians.Gaussians` from
:class:`~twoxplat.cameras.Cameras`. This module only re-exports.
"""

from __future__ import annotations

from twoxplat.render.api import BACKENDS, RASTERIZE_MODES, RENDER_MODES, pick_backend, rasterization
from twoxplat.render.scene import render_gaussians, view_dependent_opacity

__all__ = ["rasterization", "pick_backend", "render_gaussians", "view_dependent_opacity", "RENDER_MODES", "RASTERIZE_MODES",
           "BACKENDS"]
