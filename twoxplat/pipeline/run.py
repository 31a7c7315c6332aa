"""The whole chain: images (or a video) -> poses (sparse/0) -> splat (scene.ply) -> optional refine -> renders,
held-out scores.

Workspace ``WS/``: ``images/`` (the frames, for a video input), ``sparse/0`` (cameras), ``2xplat.json`` (the poses
record), ``undistorted/`` (images + PINHOLE ``sparse/0``, when the model has lens distortion: every later stage
reads these, :mod:`twoxplat.io.undistort`), ``scene.ply``, ``renders/`` (every camera), ``refined/`` (with
``refine``), ``heldout/`` + ``metrics.json`` + ``metrics_contact_sheet.png`` (with ``holdout``), ``run.json`` (this
summary). Only these names are
written; other files in the workspace (e.g. ``WS/images`` of photos) are left alone.

A stage is reused when its output exists and ``run.json`` recorded it from the same inputs (the files' resolved
paths, sizes and modification times; the workspace's own files relative to it, so a copied workspace still matches)
and options; a stage whose inputs changed is recomputed with ``overwrite`` and refused (exit 4) without
(``overwrite`` recomputes only such stages; up-to-date ones are still reused). ``run.json`` is rewritten after every
stage that changes an output, so a failed or interrupted run leaves a true record. A COLMAP model put in
``sparse/0`` by hand is used as given ("provided"), so any stage's poses can be replaced, e.g. by a COLMAP
reconstruction. All options, weights, the device and every output are checked before the first stage.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from twoxplat import console
from twoxplat.errors import OutputExistsError, TwoxplatError, UsageError, bad_input
from twoxplat.experts.checkpoints import probe_file, resolve_checkpoint, sha256_file
from twoxplat.io.atomic import atomic_path, check_writable
from twoxplat.io.colmap import distortion_models, has_model, read_cameras, read_poses
from twoxplat.io.images import list_images
from twoxplat.io import undistort as undistortion
from twoxplat.io.video import check_options as check_video_options
from twoxplat.io.video import extract_frames, is_video
from twoxplat.io.layout import MODEL, REFINED, RENDERS, model_file
from twoxplat.io.masks import check_masks, mask_path
from twoxplat.pipeline import evaluate, poses, refine, render, splat
from twoxplat.runtime import check_device_name, resolve_device

RECORD = "run.json"
#: Each stage's outputs, relative to the workspace, in the order the stages run.
OUTPUTS = {"frames": ("images",), "poses": ("sparse/0",), "undistort": (undistortion.WORKSPACE_DIR,),
           "splat": ("scene.ply",), "refine": ("refined",), "render": ("renders",),
           "eval": ("metrics.json", "heldout", "metrics_contact_sheet.png")}
#: The stages whose outputs each stage reads.
USES = {"poses": ("frames",), "undistort": ("poses",), "splat": ("poses", "undistort"),
        "refine": ("poses", "undistort", "splat"), "render": ("poses", "undistort", "splat"),
        "eval": ("poses", "undistort", "splat", "refine")}
#: ``unfinished``: a run wrote it and then failed or was interrupted, so what is there is of unknown origin.
STATUSES = ("computed", "reused", "provided", "unfinished")


@dataclass
class RunConfig:
    geometry: str = "auto"  #: poses expert: auto | da3 | sfm
    geometry_checkpoint: str | None = None
    appearance: str = "auto"  #: splat expert: auto | mvp | classical
    appearance_checkpoint: str | None = None
    #: which published file of a hub repository both learned experts load (large | giant ...; None: the default)
    variant: str | None = None
    holdout: int = 0  #: every N-th image (0, N, 2N, ...) is held out of the splat and scored (0: use all; N >= 2)
    refine: bool = False  #: align the held-out cameras to their images (EPA) before scoring them (needs holdout)
    budget_s: float | None = None  #: classical splat: optional wall-clock cap of the optimisation, seconds
    iterations: int | None = None  #: classical splat: optimisation steps (None: the expert's schedule)
    resolution: int | None = None  #: splat working resolution (None: the appearance expert's default)
    #: folder of keep masks, DIR/<image name>.png (:mod:`twoxplat.io.masks`), handed to poses, splat, refine and eval
    #: (the held-out scores are masked)
    masks: str | None = None
    precision: str = "auto"  #: da3 poses and mvp splat: auto | fp32 | bf16 (auto: bf16 on CUDA, fp32 elsewhere)
    fps: float | None = None  #: video input: frames kept per second (None: twoxplat.io.video.DEFAULT_FPS)
    max_frames: int = 300  #: video input: at most this many frames
    undistort: bool = True  #: undistort a model with lens distortion into WS/undistorted and use that
    seed: int = 0
    device: str = "auto"
    overwrite: bool = False


def held_out(names: list[str], every: int) -> list[str]:
    """LLFF convention: images 0, N, 2N, ... of the sorted list (none when ``every`` is 0)."""
    return names[::every] if every > 0 else []


def fingerprint(*paths: Path, base: Path | None = None) -> list[list]:
    """What a stage read or wrote, for every file at or below ``paths`` (sorted).

    Inputs (no ``base``): ``[resolved path, size, mtime_ns]`` (the same file spelled another way is the same input;
    photos are not read twice to be hashed). The workspace's own files (``base``: the workspace): ``[path relative
    to it, size, sha256]``, so a workspace moved or copied, with or without its times, still matches them, and a
    file replaced by hand does not, whatever its time.
    """
    out = []
    for path in paths:
        files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
        for f in files:
            if base is None:
                st = f.stat()
                out.append([os.path.realpath(f), st.st_size, st.st_mtime_ns])
            else:
                out.append([f.relative_to(base).as_posix(), f.stat().st_size, sha256_file(f)])
    return out


def _weights(checkpoint: str | None) -> list[list]:
    """The fingerprint of a local checkpoint file or folder (a hub id resolves to one; none: empty)."""
    return fingerprint(Path(checkpoint)) if checkpoint and Path(checkpoint).exists() else []


def _options(config: Any) -> dict[str, Any]:
    """A stage's options as recorded: a local checkpoint by its resolved path, like every other input."""
    options = asdict(config)
    if options.get("checkpoint") and Path(options["checkpoint"]).exists():
        options["checkpoint"] = os.path.realpath(options["checkpoint"])
    return options


def _normalize(value: Any) -> Any:
    """The JSON form (tuples as lists), so a record read back compares equal to a fresh one."""
    return json.loads(json.dumps(value, default=str))


def _exists(workspace: Path, stage: str) -> bool:
    """Whether ``stage``'s output is there (a model folder needs its model files; eval needs both its outputs)."""
    if stage == "poses":
        return has_model(workspace / "sparse" / "0")
    if stage == "undistort":
        return has_model(workspace / undistortion.WORKSPACE_DIR / "sparse" / "0")
    if stage == "refine":
        return has_model(workspace / "refined" / "sparse" / "0")
    return all((workspace / out).exists() for out in OUTPUTS[stage])


def _is_fingerprint(value: Any, stage: str) -> bool:
    """A list of ``[path, size, sha256]`` whose paths lie in ``stage``'s outputs (no hand-edited path leads
    elsewhere: the record decides what run may remove)."""
    def inside(path: str) -> bool:
        parts = PurePosixPath(path).parts
        return not PurePosixPath(path).is_absolute() and ".." not in parts and any(
            parts[:len(PurePosixPath(out).parts)] == PurePosixPath(out).parts for out in OUTPUTS[stage])

    return isinstance(value, list) and all(
        isinstance(e, list) and len(e) == 3 and isinstance(e[0], str) and inside(e[0])
        and type(e[1]) is int and isinstance(e[2], str) for e in value)


def _valid(record: Any) -> bool:
    """A stage record as run writes it; anything else (e.g. hand-edited with other types) counts as none."""
    if not isinstance(record, dict) or record.get("stage") not in OUTPUTS or record.get("status") not in STATUSES:
        return False
    stage, status = record["stage"], record["status"]
    if not _is_fingerprint(record.get("result"), stage):
        return False
    if status == "provided":  # only a model (or `poses`' own undistortion of it) is put there by another command
        return stage in ("poses", "undistort")
    return isinstance(record.get("inputs"), dict)


def _read_records(workspace: Path) -> dict[str, dict]:
    """The stage records of ``run.json``: this run's (``stages``) and the earlier ones it kept (``earlier``)."""
    try:
        record = json.loads((workspace / RECORD).read_text())
    except (OSError, ValueError):
        return {}
    rows = [r for key in ("stages", "earlier") if isinstance(record, dict) and isinstance(record.get(key), list)
            for r in record[key]]
    return {r["stage"]: r for r in rows if _valid(r)}


@contextlib.contextmanager
def _named_as_in_run(names: dict[str, str]) -> Iterator[None]:
    """Re-raise a stage's error with its option names as ``run`` spells them (``--expert`` -> ``--geometry``)."""
    try:
        yield
    except TwoxplatError as exc:
        message = str(exc)
        for old, new in names.items():
            message = re.sub(rf"(?<![\w-]){old}(?![\w-])", new, message)
        raise type(exc)(message) from None


class _Stages:
    """Runs or reuses each stage and keeps ``run.json`` true to the disk: written after every stage that changes
    an output (a reused or provided one changes nothing, and the record there already implies it), with what this
    run did so far and the earlier records of the stages it has not (yet) touched, whose outputs are still theirs."""

    def __init__(self, workspace: Path, overwrite: bool, summary: dict[str, Any]) -> None:
        self.workspace = workspace
        self.earlier = _read_records(workspace)
        self.overwrite = overwrite
        self.summary = summary
        self.rows: list[dict[str, Any]] = []

    def record(self) -> dict[str, Any]:
        done = {r["stage"] for r in self.rows}
        earlier = [self.earlier[s] for s in OUTPUTS if s in self.earlier and s not in done
                   and any((self.workspace / out).exists() for out in OUTPUTS[s])]
        return {**self.summary, "stages": self.rows, **({"earlier": earlier} if earlier else {})}

    def write(self) -> None:
        with atomic_path(self.workspace / RECORD, overwrite=True) as tmp:
            tmp.write_text(json.dumps(self.record(), indent=2) + "\n")

    def _result(self, name: str) -> list[list]:
        return _normalize(fingerprint(*(self.workspace / out for out in OUTPUTS[name]), base=self.workspace))

    def __call__(self, name: str, inputs: dict, fn: Callable[[], Any], provided: bool = False) -> None:
        inputs = _normalize(inputs)
        output = OUTPUTS[name][0]
        shown = self.workspace / output
        if _exists(self.workspace, name):
            before = self.earlier.get(name)
            status = before["status"] if before else None
            result = self._result(name)
            same_output = before is not None and before.get("result") == result
            if provided and (before is None or status == "provided" or not same_output):
                # put there by hand (or replaced since): used as given, and identified by its own files only
                console.log(f"{name}: using {shown} as given")
                self.rows.append({"stage": name, "output": output, "result": result, "status": "provided",
                                  "seconds": 0.0})
                return
            if same_output and status != "unfinished" and before["inputs"] == inputs:
                console.log(f"{name}: {shown} is up to date, reused")
                self.rows.append({"stage": name, "output": output, "inputs": inputs, "result": result,
                                  "status": "reused", "seconds": 0.0})
                return
            why = ("no record of how it was made" if before is None else
                   "an earlier run failed after writing it" if status == "unfinished" else
                   _changed(before["inputs"], inputs) if same_output else "changed since it was made")
            if not self.overwrite:
                raise OutputExistsError(f"{shown}: exists but was not made from the current inputs and "
                                        f"options ({why}); pass --overwrite to recompute it")
            console.log(f"{name}: recomputing {shown} ({why})")
        row = {"stage": name, "output": output, "inputs": inputs}
        old = self._result(name)
        start = time.perf_counter()
        try:
            fn()
        except BaseException:
            if self._result(name) != old:  # it wrote its output (atomically) and then failed
                self.rows.append({**row, "result": self._result(name), "status": "unfinished"})
                self.write()
            raise
        self.rows.append({**row, "result": self._result(name), "status": "computed",
                          "seconds": round(time.perf_counter() - start, 3)})
        self.write()

    def remove_earlier(self, name: str, why: str) -> None:
        """Remove the outputs an earlier run made for ``name`` (this run does not make them, so they would describe
        something else): only the files its record lists and unchanged since; any other file stays."""
        before = self.earlier.get(name)
        if before is None:  # only what run recorded as its own goes (this stage is never "provided")
            return
        removed = 0
        for rel, size, digest in before["result"]:
            path = self.workspace / rel
            if not path.is_file() or os.path.realpath(path) != os.path.join(os.path.realpath(self.workspace), rel):
                continue  # gone, or reached through a link: not the file run wrote there
            if [rel, size, digest] == fingerprint(path, base=self.workspace)[0]:
                path.unlink()
                removed += 1
        outputs = [self.workspace / out for out in OUTPUTS[name]]
        for folder in outputs:
            if folder.is_dir() and not folder.is_symlink():
                for sub in sorted((p for p in folder.rglob("*") if p.is_dir() and not p.is_symlink()), reverse=True):
                    if not any(sub.iterdir()):  # deepest first: folders emptied by the removal above
                        sub.rmdir()
                if not any(folder.iterdir()):
                    folder.rmdir()
        del self.earlier[name]
        kept = len(fingerprint(*(p for p in outputs if p.exists())))
        if removed:
            console.log(f"{name}: removed {removed} file(s) of an earlier run's "
                        f"{' and '.join(OUTPUTS[name])} ({why})"
                        + (f"; kept {kept} file(s) it did not write or that changed since" if kept else ""))


def _changed(before: dict, now: dict) -> str:
    keys = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
    return "changed: " + ", ".join(keys) if keys else "changed"


def _check(images: Path, workspace: Path, config: RunConfig) -> tuple[list[str], poses.PosesConfig,
                                                                       splat.SplatConfig]:
    """Everything that can be checked before the first stage: folders, options, experts and their weights, the
    device, and every output."""
    names = list_images(images)
    if os.path.realpath(workspace) == os.path.realpath(images):
        raise UsageError(f"-o {workspace}: the workspace cannot be the image folder itself (use e.g. its parent)")
    if config.holdout == 1 or config.holdout < 0:
        raise UsageError(f"--holdout {config.holdout}: expected 0 (none) or N >= 2 (every N-th image)")
    if config.refine and not config.holdout:
        raise UsageError("--refine aligns the held-out cameras before scoring them: it needs --holdout N (N >= 2)")
    if config.holdout and len(names) - len(held_out(names, config.holdout)) < 2:
        raise UsageError(f"--holdout {config.holdout}: {len(names)} images leave fewer than 2 for the splat")
    _check_outputs(workspace, images, names, config)
    if config.masks is not None:
        check_masks(config.masks, images, names)
    common = {"seed": config.seed, "device": config.device, "overwrite": True, "masks": config.masks}
    poses_config = poses.PosesConfig(expert=config.geometry, checkpoint=config.geometry_checkpoint,
                                     variant=config.variant, precision=config.precision,
                                     undistort=False, **common)  # run undistorts as a stage of its own
    with _named_as_in_run({"--expert": "--geometry", "--checkpoint": "--geometry-checkpoint"}):
        poses.validate(poses_config)
        poses_config.expert, poses_config.checkpoint = poses.choose_expert(poses_config)
        poses_config.variant = None  # the checkpoint is now the variant's file
    schedule = {k: v for k, v in (("iterations", config.iterations), ("budget_s", config.budget_s)) if v is not None}
    splat_config = splat.SplatConfig(expert=config.appearance, checkpoint=config.appearance_checkpoint,
                                     variant=config.variant,
                                     resolution=config.resolution, precision=config.precision,
                                     undistort=config.undistort, **schedule, **common)
    with _named_as_in_run({"--expert": "--appearance", "--checkpoint": "--appearance-checkpoint"}):
        splat.validate(splat_config)
        splat_config.expert, splat_config.checkpoint = splat.resolve_expert(splat_config)
        splat_config.variant = None
    for checkpoint in (poses_config.checkpoint, splat_config.checkpoint):  # a junk file fails now, not after SfM
        if checkpoint is not None:
            for path in resolve_checkpoint(checkpoint):
                probe_file(path)
    check_device_name(config.device)
    if config.device.startswith("cuda"):
        resolve_device(config.device)  # looks for CUDA now, not after SfM has written sparse/0
    if not config.overwrite:
        _check_order(workspace, config)
    return names, poses_config, splat_config


def _check_outputs(workspace: Path, images: Path, names: list[str], config: RunConfig) -> None:
    """Every output a stage will write is of the right kind, writable, holds nothing 2xplat did not write, and is not
    the image folder nor holds it; an output made from other inputs is dealt with when its stage comes (reused,
    refused or recomputed)."""
    model_dir = workspace / "sparse" / "0"
    unchecked = []  # outputs this run leaves alone, or may only remove: the images must not lie there either
    if has_model(model_dir):  # a model there is used as given: only an absent one is written
        unchecked.append(model_dir)
    else:
        check_writable(model_dir, True, is_dir=True, inputs=[images], owned=model_file, by=MODEL)
    undistortion.check_output(workspace / undistortion.WORKSPACE_DIR, True)
    check_writable(workspace / "scene.ply", True, inputs=[images])
    check_writable(workspace / "renders", True, is_dir=True, inputs=[images], by=RENDERS)  # manifest only
    if config.holdout:
        check_writable(workspace / "heldout", True, is_dir=True, inputs=[images], by=RENDERS)
        check_writable(workspace / "metrics.json", True, inputs=[images])
        check_writable(workspace / "metrics_contact_sheet.png", True, inputs=[images])
    else:
        unchecked += [workspace / "heldout", workspace / "metrics.json", workspace / "metrics_contact_sheet.png"]
    if config.refine:
        check_writable(workspace / "refined", True, is_dir=True, inputs=[images],
                       owned=refine.owned_renders(held_out(names, config.holdout)), by=REFINED)
    else:
        unchecked.append(workspace / "refined")
    check_writable(workspace / RECORD, True, inputs=[images])
    real = Path(os.path.realpath(images))
    for output in unchecked:
        if real == Path(os.path.realpath(output)) or Path(os.path.realpath(output)) in real.parents:
            raise UsageError(f"{output}: a stage output of the workspace cannot be or hold the image folder "
                             f"{images}; move the images elsewhere")


def _check_order(workspace: Path, config: RunConfig) -> None:
    """A missing output is made anew, and then every existing output made from it is refused: say so before any
    work (a predictable refusal after a long stage wastes it)."""
    chain = ["poses", *(["undistort"] if _exists(workspace, "undistort") else []), "splat",
             *(["refine"] if config.refine else []), "render", *(["eval"] if config.holdout else [])]
    for i, upstream in enumerate(chain):
        if _exists(workspace, upstream):
            continue
        for downstream in chain[i + 1:]:
            if upstream in USES[downstream] and _exists(workspace, downstream):
                raise OutputExistsError(
                    f"{workspace / OUTPUTS[upstream][0]} is missing and will be made anew, so "
                    f"{workspace / OUTPUTS[downstream][0]} (which exists) would no longer match it; pass --overwrite "
                    "to recompute both")


def main(images: Path, workspace: Path, config: RunConfig | None = None) -> dict[str, Any]:
    """Run every stage on the image folder (or video) ``images`` into ``workspace``; returns the summary (also
    ``run.json``). A video's frames are extracted first (``fps``, ``max_frames``; :func:`twoxplat.io.video.
    extract_frames`) into ``WS/images`` and matched in order by the sfm expert."""
    config = config or RunConfig()
    images, workspace = Path(images), Path(workspace)
    summary: dict[str, Any] = {"workspace": str(workspace)}
    stages = _Stages(workspace, config.overwrite, summary)
    video = images if is_video(images) else None
    if video is not None:
        check_video_options(config.fps, config.max_frames)
        images = workspace / "images"
        stages("frames", {"video": fingerprint(video), "fps": config.fps, "max_frames": config.max_frames},
               lambda: extract_frames(video, images, config.fps, config.max_frames, overwrite=True))
        summary["video"] = str(video)
    elif not images.is_dir():
        raise bad_input(images, "image folder not found")
    names, poses_config, splat_config = _check(images, workspace, config)
    if video is not None and poses_config.matcher == "auto":
        poses_config.matcher = "sequential"  # frames in capture order, as poses does for a video
    summary["images"] = len(names)
    model_dir, ply = workspace / "sparse" / "0", workspace / "scene.ply"
    options = {"seed": config.seed, "device": config.device, "masks": config.masks}

    def own(*paths: Path) -> list[list]:
        return fingerprint(*paths, base=workspace)

    masks = None if config.masks is None else Path(config.masks)
    derived = False  # whether images and masks are the workspace's own (undistorted) files

    def files(views: list[str], folder: Path | None, of_masks: bool = False) -> list[list]:
        """The image (or mask) files of ``views`` in ``folder``, an input of every stage that reads them (none
        without a folder): the workspace's own by their content, as every output of run."""
        paths = [] if folder is None else [mask_path(folder, n) if of_masks else folder / n for n in views]
        return own(*paths) if derived else fingerprint(*paths)

    stages("poses", {"images": files(names, images), "masks": files(names, masks, True),
                     "weights": _weights(poses_config.checkpoint), "options": _options(poses_config)},
           lambda: poses.main(images, workspace, poses_config), provided=True)
    registered = list(read_poses(model_dir))  # any camera model; sorted by name
    distorted = bool(distortion_models(model_dir))
    if distorted and not config.undistort:
        read_cameras(model_dir)  # --no-undistort: refused (exit 3, naming the camera) before anything changes
    if distorted:  # every later stage reads the undistorted workspace
        undistorted = workspace / undistortion.WORKSPACE_DIR
        # WS/undistorted made by `poses` from this very model is used as it is, like a model put in sparse/0
        stages("undistort", {"model": own(model_dir), "images": files(registered, images),
                             "masks": files(registered, masks, True)},
               lambda: undistortion.undistort(model_dir, images, undistorted, overwrite=True, masks=masks),
               provided=undistortion.is_current(model_dir, images, undistorted, masks))
        model_dir, images = undistorted / "sparse" / "0", undistorted / "images"
        masks = None if masks is None else undistorted / "masks"
        derived = True
        summary["undistorted"] = str(undistorted)
        splat_config.masks = None if masks is None else str(masks)
    else:
        stages.remove_earlier("undistort", "this model has no lens distortion")
    wanted = held_out(names, config.holdout)
    test = [n for n in wanted if n in registered]
    if len(test) < len(wanted):  # an unregistered view has no camera to render it from: it cannot be scored
        lost = [n for n in wanted if n not in registered]
        console.warn(f"{len(lost)} of {len(wanted)} held-out views did not register and are not scored "
                     f"({', '.join(lost[:5])}{', ...' if len(lost) > 5 else ''})"
                     + ("; no held-out score at all" if not test else ""))
    context = [n for n in registered if n not in test]
    if len(context) < 2:
        raise bad_input(model_dir, f"only {len(context)} registered view(s) left for the splat after holding out "
                        f"{len(test)}")
    summary.update(registered=len(registered), context_views=len(context), held_out=test)
    splat_config.views = ",".join(context)
    stages("splat", {"model": own(model_dir), "images": files(context, images),
                     "masks": files(context, masks, True), "weights": _weights(splat_config.checkpoint),
                     "options": _options(splat_config)},
           lambda: splat.main(images, model_dir, ply, splat_config))

    scored_model = model_dir
    if test and config.refine:
        refined = workspace / "refined"
        stages("refine", {"ply": own(ply), "model": own(model_dir), "targets": test, "masks": files(test, masks, True),
                          "options": options},
               lambda: refine.main(ply, model_dir, images, refined, refine.RefineConfig(
                   targets=test, masks=masks, undistort=config.undistort, seed=config.seed,
                   device=config.device, overwrite=True)))
        scored_model = refined / "sparse" / "0"
    renders = workspace / "renders"
    stages("render", {"ply": own(ply), "model": own(model_dir)},
           lambda: render.main(ply, model_dir, renders, render.RenderConfig(undistort=config.undistort,
                                                                             device=config.device, overwrite=True)))

    if test:
        scored, metrics_path = workspace / "heldout", workspace / "metrics.json"
        stages("eval", {"ply": own(ply), "model": own(scored_model), "images": files(test, images),
                        "masks": files(test, masks, True), "options": options},
               lambda: (
                   render.main(ply, scored_model, scored, render.RenderConfig(
                       names=test, undistort=config.undistort, device=config.device, overwrite=True)),
                   evaluate.main(scored, images, output=metrics_path, config=evaluate.EvalConfig(
                       masks=masks, device=config.device, overwrite=True, seed=config.seed))))
        image_metrics = json.loads(metrics_path.read_text())["images"]["summary"]
        summary["metrics"] = {k: v["mean"] for k, v in image_metrics.items()}
        summary["contact_sheet"] = str(workspace / "metrics_contact_sheet.png")
    else:  # the earlier scores are of another splat, or of views this run trains on
        stages.remove_earlier("eval", "this run scores no held-out view")
    stages.write()
    return stages.record()
