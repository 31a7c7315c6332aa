"""Reading model checkpoints for both experts: files, folders and locally cached hub ids.

* :func:`resolve_checkpoint` -- path or hub id -> the weight file(s) on disk (never downloads unless asked).
* :func:`read_state_dict` -- ``dict[str, Tensor]`` from ``.safetensors`` or ``.pt`` (the ``"ema"`` entry of a
  training checkpoint when present, else the dict itself; always ``weights_only=True``).
* :func:`read_config` -- the ``config.json`` beside the weights (``{}`` when there is none).
* :func:`select_prefix` -- keep the keys under a prefix and strip it.
* :func:`load_into` -- strict loading with a :class:`LoadReport`; shared-tensor aliases (e.g. the DualDPT
  LayerNorm that files store once) count as loaded.

Errors: :class:`~twoxplat.errors.MissingWeightsError` when nothing exists at the given place (one line naming
what to fetch and where to put it), :class:`~twoxplat.errors.BadInputError` for an unreadable file or a
state dict that does not fit the module.
"""

from __future__ import annotations

import fnmatch
import json
import os
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

from twoxplat.cache import read_json, write_json
from twoxplat.errors import MissingWeightsError, NotAvailableError, UsageError, bad_input
from twoxplat.experts import hub
from twoxplat.experts.hub import split_spec

#: ``owner/name`` as on the Hugging Face hub (only tried when no such local path exists).
HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")
WEIGHT_SUFFIXES = (".safetensors", ".pt", ".pth", ".ckpt", ".bin")
SHOW = 5  # key names quoted per category in error messages


# ------------------------------------------------------------------------------------------ resolving
def hub_cache_dir() -> Path:
    """The Hugging Face hub cache: ``$HF_HUB_CACHE``, else ``$HF_HOME/hub``, else ``~/.cache/huggingface/hub``."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"])
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]) / "hub"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "huggingface" / "hub"


def cached_snapshot(repo_id: str, revision: str = "main") -> Path | None:
    """The local snapshot folder of a hub model repo (``HF_HUB_OFFLINE`` semantics), or None."""
    repo = hub_cache_dir() / ("models--" + repo_id.replace("/", "--"))
    ref = repo / "refs" / revision
    if ref.is_file():
        snapshot = repo / "snapshots" / ref.read_text().strip()
        return snapshot if snapshot.is_dir() else None
    snapshots = sorted(p for p in (repo / "snapshots").glob("*") if p.is_dir())
    return snapshots[-1] if len(snapshots) == 1 else None


def _download(repo_id: str) -> Path:
    try:
        from huggingface_hub import snapshot_download
    except ImportError as err:
        raise NotAvailableError(
            f"{repo_id}: downloading needs huggingface_hub (pip install 'twoxplat[hub]'), or fetch the files yourself"
        ) from err
    patterns = ["*.safetensors", "*.json", "*.pt"]
    return Path(snapshot_download(repo_id, allow_patterns=patterns))


def _weights_in_folder(folder: Path) -> list[Path]:
    """``model.safetensors``; else the shards of a ``*.safetensors.index.json`` or a single ``*.safetensors``;
    else the lexicographically last ``*.pt`` (the latest of a run's numbered checkpoints)."""
    if (folder / "model.safetensors").is_file():
        return [folder / "model.safetensors"]
    index = sorted(folder.glob("*.safetensors.index.json"))
    if index:
        shards = sorted(set(json.loads(index[0].read_text())["weight_map"].values()))
        return [folder / s for s in shards]
    tensors = sorted(folder.glob("*.safetensors"))
    if len(tensors) == 1:
        return tensors
    if len(tensors) > 1:
        raise bad_input(folder, f"several .safetensors files and no index: pass one of {[p.name for p in tensors]}")
    pts = sorted(folder.glob("*.pt"))
    if pts:
        return [pts[-1]]
    raise MissingWeightsError(f"{folder}: no model.safetensors, *.safetensors or *.pt checkpoint in this folder")


def is_hub_spec(source: str | Path) -> bool:
    """``owner/name`` or ``owner/name:FILENAME`` that is not a local path."""
    if Path(source).expanduser().exists():
        return False
    repo, filename = split_spec(str(source))
    return bool(HUB_ID.match(repo)) and (filename is not None or not repo.endswith(WEIGHT_SUFFIXES))


def _snapshot_or_raise(repo: str, download: bool, hint: str | None) -> Path:
    snapshot = cached_snapshot(repo)
    if snapshot is None and download:
        snapshot = _download(repo)
    if snapshot is None:
        raise MissingWeightsError(
            f"{repo}: not in the local Hugging Face cache ({hub_cache_dir()}); fetch it with "
            f"`huggingface-cli download {repo}` (or download its weight file and pass that path)"
            + (f"; {hint}" if hint else "")
        )
    return snapshot


def resolve_hub(spec: str, expert: str | None = None, *, download: bool = False,
                hint: str | None = None, variant: str | None = None) -> tuple[Path, str]:
    """``(file, why)`` for a hub spec: ``REPO:FILENAME`` names the file; for a repository of
    :data:`twoxplat.experts.hub.REPOS` ``expert`` (``geometry`` | ``appearance``) takes its preferred file present
    in the snapshot (of ``variant`` only, when given); any other repository goes by the folder rules
    (:func:`_weights_in_folder`, first file). Raises MissingWeightsError (no snapshot, no such file, none of the
    expert's files), BadInputError (an ambiguous unknown repository) or UsageError (a variant that does not
    exist or cannot apply)."""
    repo, filename = split_spec(spec)
    if variant is not None and (filename is not None or repo not in hub.REPOS or expert is None):
        raise UsageError(f"--variant {variant}: chooses among the published files of a supported hub repository "
                         f"({', '.join(hub.REPOS)}), not with {spec}")
    snapshot = _snapshot_or_raise(repo, download, hint)
    if filename is not None:
        path = snapshot / filename
        if not path.is_file():
            present = sorted(p.name for p in snapshot.iterdir() if p.name.endswith(WEIGHT_SUFFIXES))
            raise MissingWeightsError(f"{spec}: no file {filename} in the cached snapshot of {repo} "
                                      f"(it holds {present or 'no weight files'})")
        entry = hub.lookup(repo, filename)
        if entry is not None and expert is not None and expert not in hub.ROLES[entry.role]:
            raise bad_input(spec, f"{filename} holds no {expert} expert ({hub.describe(entry)})")
        return path, "named explicitly" + (f" ({hub.describe(entry)})" if entry else "")
    if expert is not None:
        try:
            chosen = hub.pick(repo, expert, {p.name for p in snapshot.iterdir() if p.is_file()}, variant)
        except ValueError as err:
            raise UsageError(str(err)) from None
        except LookupError as err:
            raise MissingWeightsError(str(err) + (f"; {hint}" if hint else "")) from None
        if chosen is not None:
            entry, why = chosen
            return snapshot / entry.name, f"{why} of {repo} ({hub.describe(entry)})"
    return _weights_in_folder(snapshot)[0], f"the weight file of {repo}"


def resolve_checkpoint(source: str | Path, *, download: bool = False, hint: str | None = None,
                       expert: str | None = None) -> list[Path]:
    """Weight files for ``source``: a file, a folder (see :func:`_weights_in_folder`) or a hub id
    ``owner/name`` (or ``owner/name:FILENAME``) looked up in the local hub cache only, unless ``download=True``.
    With ``expert``, a known repository gives that expert's file (:func:`resolve_hub`).

    ``hint`` is appended to the missing-weights message (e.g. where the file is published).
    """
    path = Path(source).expanduser()
    if path.is_file():
        return [path]
    if path.is_dir():
        return _weights_in_folder(path)
    text = str(source)
    if is_hub_spec(text):
        if split_spec(text)[1] is not None or expert is not None:
            return [resolve_hub(text, expert, download=download, hint=hint)[0]]
        return _weights_in_folder(_snapshot_or_raise(text, download, hint))
    raise MissingWeightsError(
        f"{path}: checkpoint file not found; download it and put it at this path" + (f" ({hint})" if hint else "")
    )


# ------------------------------------------------------------------------------------------ provenance
#: Cache file of the weight digests (:mod:`twoxplat.cache`).
DIGEST_CACHE = "sha256.json"


def sha256_file(path: str | os.PathLike) -> str:
    """The sha256 of a file, read in 16 MiB blocks."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 24), b""):
            digest.update(block)
    return digest.hexdigest()


def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 of a weight file, computed once per file version: cached by resolved path, size and mtime in
    ``~/.cache/twoxplat/sha256.json`` (a cache that cannot be read or written is only slower)."""
    path = Path(os.path.realpath(path))
    st = path.stat()
    key = f"{path}|{st.st_size}|{st.st_mtime_ns}"
    cache = read_json(DIGEST_CACHE)
    if isinstance(cache.get(key), str):
        return cache[key]
    cache = {k: v for k, v in cache.items() if not k.startswith(f"{path}|")}
    cache[key] = sha256_file(path)
    write_json(DIGEST_CACHE, cache)
    return cache[key]


def weights_record(files: list[Path], module: nn.Module, expert: str) -> dict:
    """What a stage records about the weights it loaded: the files with their sha256, variant and licence (from
    :data:`twoxplat.experts.hub.REPOS` when the file is a published one), and the parameter count of ``module``.
    Also logged, once, for the user."""
    from twoxplat import console
    from twoxplat.experts import hub

    entries = []
    for path in files:
        known = hub.identify(path)
        entries.append({"file": str(path), "sha256": file_sha256(path),
                        "variant": known.variant if known else None,
                        "licence": known.licence if known else None,
                        "published": hub.describe(known) if known else None})
    parameters = sum(p.numel() for p in module.parameters())
    for e in entries:
        what = e["published"] or "not a published file"
        console.log(f"{expert} weights: {e['file']} ({what}; {parameters:,} parameters; sha256 {e['sha256'][:12]}…)")
    return {"files": entries, "parameters": parameters}


# --------------------------------------------------------------------------------------------- reading
def probe_file(path: str | os.PathLike) -> None:
    """Raise :class:`BadInputError` when the weight file ``path`` cannot be a checkpoint, reading only its first
    bytes (a .safetensors header; a .pt zip archive or pickle): for checks before any work, where loading the
    weights themselves would cost seconds and gigabytes."""
    path = Path(path)
    if path.is_dir() or not path.exists():
        return
    with open(path, "rb") as f:
        head = f.read(8)
        if path.suffix == ".safetensors":
            size = int.from_bytes(head, "little") if len(head) == 8 else 0
            header = f.read(min(size, 100 << 20)) if size else b""
            try:
                ok = len(header) == size > 0 and isinstance(json.loads(header), dict)
            except ValueError:
                ok = False
            if not ok:
                raise bad_input(path, "not a readable .safetensors file (its header is not a JSON table)")
            return
    if not (zipfile.is_zipfile(path) or head[:1] == b"\x80"):
        raise bad_input(path, "not a PyTorch checkpoint (neither a zip archive nor a pickle)")


def _read_file(path: Path) -> dict[str, Tensor]:
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(path, device="cpu")
        except (SafetensorError, OSError, ValueError) as err:
            raise bad_input(path, f"not a readable .safetensors file ({err})") from err
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle/zip errors of all kinds: the file is not a plain weights checkpoint
        # torch's message is a paragraph of advice to load unsafely; keep the reason it gives
        reason = str(err).split("WeightsUnpickler error:")[-1].strip().splitlines()[0] if str(err) else ""
        reason = f"{type(err).__name__}: {reason}" if reason else type(err).__name__
        raise bad_input(path, f"cannot read as a PyTorch checkpoint with weights_only=True ({reason})") from err
    if isinstance(obj, dict) and isinstance(obj.get("ema"), dict):
        obj = obj["ema"]
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, Tensor) for v in obj.values()):
        keys = list(obj)[:SHOW] if isinstance(obj, dict) else type(obj).__name__
        raise bad_input(path, f"expected a state dict of tensors (or one under 'ema'), found {keys}")
    return obj


def read_state_dict(source: str | Path, *, download: bool = False, hint: str | None = None,
                    expert: str | None = None) -> dict[str, Tensor]:
    """All tensors of a checkpoint (CPU), keys as stored. See :func:`resolve_checkpoint` for ``source`` and
    ``expert`` (which file of a known hub repository)."""
    state: dict[str, Tensor] = {}
    for path in resolve_checkpoint(source, download=download, hint=hint, expert=expert):
        state.update(_read_file(path))
    return state


def read_config(source: str | Path) -> dict:
    """``config.json`` of a checkpoint folder, of a file's folder, or of a cached hub id; ``{}`` if absent."""
    path = Path(source).expanduser()
    if not path.exists() and HUB_ID.match(str(source)):
        path = cached_snapshot(str(source)) or path
    folder = path if path.is_dir() else path.parent
    config = folder / "config.json"
    if not config.is_file():
        return {}
    try:
        return json.loads(config.read_text())
    except json.JSONDecodeError as err:
        raise bad_input(config, f"invalid JSON ({err})") from err


def select_prefix(state: dict[str, Tensor], prefix: str) -> dict[str, Tensor]:
    """The entries whose key starts with ``prefix``, with the prefix removed (``""`` keeps everything)."""
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


# --------------------------------------------------------------------------------------------- loading
@dataclass
class LoadReport:
    """What :func:`load_into` did. All entries are module-side key names.

    Attributes:
        loaded: keys copied from the state dict.
        aliased: keys absent from the state dict but filled through a tensor they share with a loaded key.
        missing_allowed: keys absent and matched by ``allowed_missing`` (they keep their current values).
        ignored: state-dict keys the module does not have, matched by ``ignore``.
        missing, unexpected, mismatched: problems; non-empty only in the report carried by the raised error.
            ``mismatched`` holds ``(key, state shape, module shape)``.
    """

    loaded: list[str] = field(default_factory=list)
    aliased: list[str] = field(default_factory=list)
    missing_allowed: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, tuple, tuple]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def summary(self) -> str:
        """One line: counts and the first few names of each problem."""

        def part(label: str, items: list) -> str:
            shown = ", ".join(str(i) for i in items[:SHOW]) + (", ..." if len(items) > SHOW else "")
            return f"{len(items)} {label} ({shown})"

        mism = [f"{k}: file {list(a)} vs model {list(b)}" for k, a, b in self.mismatched]
        parts = [part(label, items) for label, items in
                 (("missing", self.missing), ("unexpected", self.unexpected), ("wrong-shape", mism)) if items]
        return "; ".join(parts) if parts else f"{len(self.loaded)} tensors loaded"


def _matches(key: str, patterns: tuple[str, ...] | list[str]) -> bool:
    return any(fnmatch.fnmatchcase(key, p) for p in patterns)


def load_into(module: nn.Module, state: dict[str, Tensor], *, ignore: tuple[str, ...] = (),
              allowed_missing: tuple[str, ...] = (), source: str | Path | None = None,
              assign: bool = False) -> LoadReport:
    """Load ``state`` into ``module`` with strict key and shape checks.

    Args:
        ignore: glob patterns (``fnmatch``) of state keys the module may lack, e.g. ``("gs_head.*",)``.
        allowed_missing: glob patterns of module keys the state may lack.
        source: file name used in error messages.
        assign: adopt the state's tensors as the module's parameters instead of copying (for a module built
            on the ``meta`` device; keys matched by ``allowed_missing`` would then stay on ``meta``).
    Raises:
        BadInputError naming ``source`` with the counts and first names of missing / unexpected / wrong-shape
        keys (the full :class:`LoadReport` is its ``.report``); nothing is loaded in that case.
    """
    expected = module.state_dict(keep_vars=True)
    report = LoadReport()
    for key, value in state.items():
        if key not in expected:
            (report.ignored if _matches(key, ignore) else report.unexpected).append(key)
        elif tuple(value.shape) != tuple(expected[key].shape):
            report.mismatched.append((key, tuple(value.shape), tuple(expected[key].shape)))
        else:
            report.loaded.append(key)
    filled = {id(expected[k]) for k in report.loaded}
    for key, tensor in expected.items():
        if key in state:
            continue
        if id(tensor) in filled:
            report.aliased.append(key)
        elif _matches(key, allowed_missing):
            report.missing_allowed.append(key)
        else:
            report.missing.append(key)
    if not report.ok:
        where = source if source is not None else "checkpoint"
        hint = " (wrong checkpoint for this model?)" if not report.loaded else ""
        error = bad_input(where, f"weights do not fit {type(module).__name__}{hint}: {report.summary()}")
        error.report = report
        raise error
    with torch.no_grad():
        module.load_state_dict({k: state[k] for k in report.loaded}, strict=False, assign=assign)
    return report
