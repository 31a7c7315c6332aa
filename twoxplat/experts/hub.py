"""The Hugging Face repositories whose published weight files the tool knows (torch-free).

A hub id names a repository; for a known repository the file each expert loads is chosen from this table, not by
guessing from the folder's contents:

* ``geometry`` (``poses``' da3 expert): the DA3 network, inside a 2Xplat ``.pt`` (its fine-tuned geometry expert,
  keys ``pose_regressor.model.*``) or in an upstream DA3 ``.safetensors``;
* ``appearance`` (``splat``'s mvp expert): the MVP network, inside a 2Xplat ``.pt`` or an MVP ``.pt``.

Each expert takes the first file of its preference order that is in the local snapshot, so the documented default
(2Xplat-L, ``2xplat_large_dl3dv_lr.pt``, for ``HwasikJeong/2Xplat``) wins when present. ``REPO:FILENAME`` picks a
file explicitly. Unknown repositories fall back to the generic folder rules of
:func:`twoxplat.experts.checkpoints.resolve_checkpoint`, which refuse ambiguity.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

GEOMETRY, APPEARANCE = "geometry", "appearance"
#: What a file holds: both experts (a 2Xplat checkpoint), one of them, or a layout the tool cannot load.
ROLES = {"2xplat": (GEOMETRY, APPEARANCE), "mvp": (APPEARANCE,), "da3": (GEOMETRY,), "unsupported": ()}
DEFAULT_REPO = "HwasikJeong/2Xplat"
#: The 2Xplat checkpoints state no licence, but fine-tune DA3-LARGE / DA3-GIANT-1.1, whose README grants CC BY-NC 4.0.
TWOXPLAT_TERMS = "no licence stated; non-commercial in practice (built on DA3-{}, CC BY-NC 4.0)"
NOT_STATED = "licence not stated"
#: DA3-LARGE-1.1: the DA3 README says CC BY-NC 4.0, while its Hugging Face card says Apache-2.0.
LARGE_11_TERMS = "CC-BY-NC-4.0 (DA3 README; the hub card says Apache-2.0)"
#: Licences that allow commercial use, for the line that names a commercially usable choice.
COMMERCIAL_CHOICE = ("commercially usable: the sfm and classical experts (no weights), or DA3-SMALL / DA3-BASE "
                     "(Apache-2.0) for geometry")
#: The ``--help`` line of the stages that may load weights.
LICENCE_NOTE = f"Licences: each weight file's is printed when it loads and recorded in the outputs; {COMMERCIAL_CHOICE}."


@dataclass(frozen=True)
class HubFile:
    name: str  #: file name in the repository
    role: str  #: a key of :data:`ROLES`
    variant: str  #: large | giant | small | base | v2 | mvp-224 | mvp-960
    licence: str  #: as the publisher states it (or that it states none)
    note: str


@dataclass(frozen=True)
class HubRepo:
    repo_id: str
    files: tuple[HubFile, ...]  #: in order of preference for each expert that can load them

    def for_expert(self, expert: str) -> list[HubFile]:
        return [f for f in self.files if expert in ROLES[f.role]]


def _da3(repo: str, variant: str, licence: str) -> HubRepo:
    return HubRepo(repo, (HubFile("model.safetensors", "da3", variant, licence, f"upstream DA3-{variant}"),))


REPOS: dict[str, HubRepo] = {r.repo_id: r for r in (
    HubRepo(DEFAULT_REPO, (
        HubFile("2xplat_large_dl3dv_lr.pt", "2xplat", "large", TWOXPLAT_TERMS.format("LARGE"),
                "2Xplat-L, 224², both experts (default)"),
        HubFile("2xplat_dl3dv_lr.pt", "2xplat", "giant", TWOXPLAT_TERMS.format("GIANT-1.1"),
                "2Xplat-G, 224², both experts"),
        HubFile("mvp_dl3dv_lr.pt", "mvp", "mvp-224", NOT_STATED, "MVP at 224², the appearance expert's initial weights"),
        HubFile("da3_large.safetensors", "da3", "large", "CC-BY-NC-4.0", "upstream DA3-L, the geometry expert's init"),
        HubFile("da3_giant.safetensors", "da3", "giant", "CC-BY-NC-4.0", "upstream DA3-G, the geometry expert's init"),
        HubFile("2xplat_v2_hr.pt", "unsupported", "v2", NOT_STATED, "2Xplat v2: layout not published, not loadable"),
    )),
    HubRepo("Gynjn/MVP", (HubFile("mvp.pt", "mvp", "mvp-960", NOT_STATED, "original MVP, 960x540, patch 8"),)),
    _da3("depth-anything/DA3-SMALL", "small", "Apache-2.0"),
    _da3("depth-anything/DA3-BASE", "base", "Apache-2.0"),
    _da3("depth-anything/DA3-LARGE", "large", "CC-BY-NC-4.0"),
    _da3("depth-anything/DA3-LARGE-1.1", "large", LARGE_11_TERMS),
    _da3("depth-anything/DA3-GIANT", "giant", "CC-BY-NC-4.0"),
    _da3("depth-anything/DA3-GIANT-1.1", "giant", "CC-BY-NC-4.0"),
)}


def split_spec(spec: str) -> tuple[str, str | None]:
    """``"owner/name:file.pt"`` -> ``("owner/name", "file.pt")``; ``"owner/name"`` -> ``("owner/name", None)``."""
    repo, sep, filename = spec.partition(":")
    return (repo, filename) if sep and filename else (spec, None)


def lookup(repo_id: str, filename: str) -> HubFile | None:
    """The table entry of ``filename`` in ``repo_id`` (None for unknown repositories or files)."""
    repo = REPOS.get(repo_id)
    return next((f for f in repo.files if f.name == filename), None) if repo else None


def identify(path: str | Path) -> HubFile | None:
    """The table entry of a weight file on disk: by its repository when the path lies in a Hugging Face cache
    snapshot (``…/models--OWNER--NAME/snapshots/REV/FILE``), else by a file name that only one repository
    publishes; None otherwise (e.g. a bare ``model.safetensors``, which every DA3 repository names alike)."""
    path = Path(path)
    for part in path.parts:
        if part.startswith("models--"):
            entry = lookup(part[len("models--"):].replace("--", "/", 1), path.name)
            if entry is not None:
                return entry
    matches = [f for r in REPOS.values() for f in r.files if f.name == path.name]
    return matches[0] if len(matches) == 1 else None


def variants(repo_id: str, expert: str) -> list[str]:
    """The ``--variant`` values of a known repository for ``expert`` (in table order, no repeats)."""
    repo = REPOS.get(repo_id)
    return list(dict.fromkeys(f.variant for f in repo.for_expert(expert))) if repo else []


def pick(repo_id: str, expert: str, present: set[str] | list[str],
         variant: str | None = None) -> tuple[HubFile, str] | None:
    """``(file, reason)``: the file ``expert`` loads from a snapshot of a known repository holding ``present``
    (names), restricted to ``variant`` when given; None when the repository is unknown. Raises ValueError for a
    variant the repository does not publish for that expert, LookupError when none of the candidate files is
    present."""
    repo = REPOS.get(repo_id)
    if repo is None:
        return None
    candidates = repo.for_expert(expert)
    if variant is not None:
        if variant not in variants(repo_id, expert):
            raise ValueError(f"--variant {variant}: {repo_id} publishes the {expert} expert as "
                             f"{', '.join(variants(repo_id, expert)) or 'nothing'}")
        candidates = [c for c in candidates if c.variant == variant]
    for rank, entry in enumerate(candidates):
        if entry.name in present:
            if variant is not None:
                why = f"--variant {variant}"
            elif rank == 0:
                why = "the documented default"
            else:
                why = f"the first present of {', '.join(c.name for c in candidates)}"
            return entry, why
    raise LookupError(f"{repo_id}: the local snapshot holds none of the {expert} expert's published files "
                      f"({', '.join(c.name for c in candidates)})")


def describe(entry: HubFile) -> str:
    """``2xplat_large_dl3dv_lr.pt: 2Xplat-L, ... (licence ...)`` for log lines."""
    return f"{entry.name}: {entry.note}; {entry.licence}"


def table() -> str:
    """The supported repositories in one paragraph (for ``--help``): ``REPO: file (experts, variant, licence)``."""
    parts = []
    for repo in REPOS.values():
        files = "; ".join(f"{f.name} ({'+'.join(ROLES[f.role]) or 'not loadable'}, {f.variant}, "
                          f"{f.licence})" for f in repo.files)
        parts.append(f"{repo.repo_id}: {files}")
    return " | ".join(parts)
