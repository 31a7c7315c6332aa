"""What an expert is, and the registry of them by role and name.

A role is one job of the pipeline: ``geometry`` (images -> cameras, the ``poses`` stage) and ``appearance`` (posed
images -> Gaussians, ``splat``). (Refinement, :mod:`twoxplat.experts.refinement`, holds the optimisers that
``refine`` and the classical expert share; they are algorithms with their own options, not interchangeable
experts.) Each expert is one adapter module with a ``run`` function (the protocols below give its signature per role); the stage looks
the expert up here by name and knows nothing else about it. The registry holds only strings, so the CLI builds its
``--expert`` choices and ``--help`` text from it without importing torch.

Adding an expert: write its adapter module (e.g. ``twoxplat/experts/geometry/myexpert/run.py`` with ``run``),
then add one :class:`Expert` line to :data:`EXPERTS`. ``docs/architecture.md`` says the same, with the files.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    import numpy as np
    import pycolmap

    from twoxplat.cameras import Cameras
    from twoxplat.gaussians import Gaussians

ROLES = ("geometry", "appearance")


@dataclass(frozen=True)
class Expert:
    """One registry entry.

    Attributes:
        name: the ``--expert`` value.
        role: one of :data:`ROLES`.
        summary: one line for ``--help`` and the docs.
        adapter: import path of the module holding ``run`` (imported only when the expert runs).
        learned: whether it loads network weights (``auto`` prefers a learned expert whose weights are found).
        options: name of the adapter's frozen options dataclass: the stage options this expert reads, filled
            by :func:`options_for` from the stage config's fields of the same names (the expert never sees the
            stage config itself, nor the options of another expert).
    """

    name: str
    role: str
    summary: str
    adapter: str
    learned: bool
    options: str

    def load(self) -> ModuleType:
        """The adapter module (its ``run`` follows the protocol of :attr:`role`)."""
        return importlib.import_module(self.adapter)

    def options_for(self, config: object) -> object:
        """The adapter's :attr:`options` dataclass with each field taken from ``config``'s attribute of that name."""
        cls = getattr(self.load(), self.options)
        return cls(**{f.name: getattr(config, f.name) for f in fields(cls)})


EXPERTS: tuple[Expert, ...] = (
    Expert("da3", "geometry", "Depth Anything 3 (the 2Xplat geometry expert, or an upstream DA3 file): one forward "
           "pass predicts every camera", "twoxplat.experts.geometry.da3.run", learned=True, options="DA3Options"),
    Expert("sfm", "geometry", "classical structure from motion (pycolmap: SIFT, matching, incremental or global "
           "mapping)", "twoxplat.experts.geometry.sfm.run", learned=False, options="SfMExpertOptions"),
    Expert("mvp", "appearance", "MVP, the 2Xplat appearance expert: pixel-aligned Gaussians from one forward pass",
           "twoxplat.experts.appearance.mvp.run", learned=True, options="MVPOptions"),
    Expert("classical", "appearance", "plane-sweep MVS, pixel-aligned Gaussians, then a fixed photometric "
           "optimisation (no weights)", "twoxplat.experts.appearance.classical.run", learned=False,
           options="ClassicalOptions"),
)


def experts(role: str) -> tuple[Expert, ...]:
    """The experts of ``role``, in registry order."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}")
    return tuple(e for e in EXPERTS if e.role == role)


def names(role: str) -> tuple[str, ...]:
    """The ``--expert`` values of ``role``."""
    return tuple(e.name for e in experts(role))


def get(role: str, name: str) -> Expert:
    """The expert ``name`` of ``role``; ``KeyError`` when there is none."""
    for expert in experts(role):
        if expert.name == name:
            return expert
    raise KeyError(f"no {role} expert {name!r}; expected one of {', '.join(names(role))}")


def summaries(role: str) -> str:
    """``name: summary; ...`` of the experts of ``role``, for ``--help``."""
    return "; ".join(f"{e.name}: {e.summary}" for e in experts(role))


def choices(role: str, auto: str | None = None) -> str:
    """``--expert`` help text: ``a | b | auto (...)`` from the registry."""
    listed = " | ".join(names(role))
    return f"{listed} | auto ({auto})" if auto else listed


# --------------------------------------------------------------------------------------------- protocols
@dataclass
class GeometryResult:
    """What a geometry expert hands to the ``poses`` stage.

    Attributes:
        reconstruction: registered images with PINHOLE cameras at the stored image size, names as listed;
            points3D optional (with tracks when triangulated). Any world frame: the stage re-anchors it.
        registered: registered image names, in input order.
        stats: JSON-able facts for the summary (``mean_reprojection_error_px``, ``timings`` in s, ...).
        unit_scale: whether the expert's scale is arbitrary, so the stage may normalise it.
        depth: optional ``{name: [H, W] float32}`` z-depth at the stored image size, in the units of
            ``reconstruction``; the stage scales it with the model and writes it.
    """

    reconstruction: "pycolmap.Reconstruction"
    registered: list[str]
    stats: dict = field(default_factory=dict)
    unit_scale: bool = True
    depth: "dict[str, np.ndarray] | None" = None


class GeometryExpert(Protocol):
    def run(self, image_dir: Path, names: list[str], size: tuple[int, int], options, checkpoint: str | None
            ) -> GeometryResult:
        """Cameras of ``names`` (all ``size`` = (width, height) px) in ``image_dir``; ``options`` is the expert's
        own options dataclass (:attr:`Expert.options`), ``checkpoint`` the weights chosen for a learned expert."""


@dataclass
class AppearanceResult:
    """What an appearance expert hands to the ``splat`` stage: Gaussians in the cameras' world frame, JSON-able
    stats (``resolution`` [W, H] of the working images among them) and the seconds of its steps."""

    gaussians: "Gaussians"
    stats: dict
    timings: dict[str, float] = field(default_factory=dict)


def check_gaussian_count(count: int, max_gaussians: int, what: str) -> None:
    """The ``--max-gaussians`` limit that every appearance expert honours: a :class:`UsageError` (exit 2) naming
    ``what`` (e.g. "6 views at 224x224 px would give") and the count."""
    from twoxplat.errors import UsageError

    if count > max_gaussians:
        raise UsageError(f"{what} {count:,} Gaussians, more than --max-gaussians {max_gaussians:,}; use fewer "
                         "--views or a lower --resolution, or raise --max-gaussians")


class AppearanceExpert(Protocol):
    def run(self, images: Path, cameras: "Cameras", points: "np.ndarray | None", options, checkpoint: str | None,
            resolution: int) -> AppearanceResult:
        """Gaussians for the context ``cameras`` (stored-size intrinsics) from the images of ``images``;
        ``points`` ``[P, 3]`` are the model's sparse points (or None), ``options`` the expert's own options
        dataclass (:attr:`Expert.options`), ``resolution`` the working size the stage chose."""
