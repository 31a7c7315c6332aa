"""Training data: multi-view scenes with ground-truth cameras, and the frame-window view sampling of §5.3.

Dataset layouts (``find_scenes``, ``format="auto"`` tries them in this order), the files read by
:mod:`twoxplat.io.datasets`:

* ``dl3dv``: DL3DV undistorted per scene as the official code reads it (Long-LRM format): one
  ``opencv_cameras.json`` per scene folder, ``file_path`` relative to the JSON. Frames keep the file's order
  (capture order).
* ``re10k``: RealEstate10K as converted by pixelSplat-family tools: ``*.torch`` chunk files of examples; the
  intrinsics are de-normalised with the first frame's size. Frames keep the chunk's (temporal) order.
* ``nerfstudio``: a ``transforms.json`` per scene (DL3DV's own files; OpenGL c2w, sorted by image name, lens
  distortion refused).
* ``colmap``: COLMAP workspaces ``<scene>/images`` + ``<scene>/sparse/0`` (pinhole cameras), sorted by name.

Cameras whose stored size differs from the image by one common factor (a downscaled copy) are rescaled; scenes
with non-finite poses, rotations with det ≠ 1 or translations above 1e3 are skipped, as the official loader does.
Every image goes through :func:`twoxplat.io.preprocess.resize_crop` (resize to cover, centre square crop).
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from twoxplat import console
from twoxplat.cameras import Cameras, intrinsics_matrix, invert_se3, scale_intrinsics
from twoxplat.errors import UsageError, bad_input
from twoxplat.io.datasets import (
    DL3DV_CAMERAS,
    chunk_image,
    chunk_image_size,
    pixelsplat_cameras,
    read_chunk,
    read_opencv_cameras,
    read_transforms,
    resolve_image,
)
from twoxplat.io.images import load_image, size_mismatch
from twoxplat.io.preprocess import resize_crop
from twoxplat.training.model import Batch

FORMATS = ("auto", "dl3dv", "re10k", "nerfstudio", "colmap")
MAX_TRANSLATION = 1e3


# ---------------------------------------------------------------------------------------------- scenes
@dataclass
class Scene:
    """One scene: frames in temporal order with GT cameras at the stored image size.

    Attributes:
        name: scene id; cameras: the frames (``names`` are frame ids, ``w2c`` float64 OpenCV, ``K`` pixels).
        folder: where ``cameras.names`` live (file-based layouts); chunk, example: the RE10K chunk and entry.
    """

    name: str
    cameras: Cameras
    folder: Path | None = None
    chunk: Path | None = None
    example: int = 0

    def __len__(self) -> int:
        return len(self.cameras)

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` as ``[H, W, 3]`` RGB (uint8 for RE10K and 8-bit files, float32 in [0, 1] otherwise)."""
        if self.chunk is not None:
            return chunk_image(_cached_chunk(self.chunk)[self.example]["images"][i])
        return load_image(self.folder / self.cameras.names[i])


#: :func:`read_chunk` keeping the last two chunks in memory (frames are decoded from their scene's chunk).
_cached_chunk = functools.lru_cache(maxsize=2)(read_chunk)


def read_re10k_chunk(path: Path) -> list[Scene]:
    """The scenes of one pixelSplat-format ``.torch`` chunk (intrinsics de-normalised with the first frame's size)."""
    scenes = []
    for e, example in enumerate(_cached_chunk(path)):
        n = len(example["cameras"])
        width, height = chunk_image_size(example["images"][0])
        w2c, fxfycxcy = pixelsplat_cameras(example["cameras"], (width, height))
        key = str(example.get("key", f"{path.stem}_{e}"))
        names = [f"{key}/{int(t)}" for t in example.get("timestamps", torch.arange(n))]
        cameras = Cameras(names=names, w2c=w2c, K=intrinsics_matrix(fxfycxcy),
                          width=torch.full((n,), width, dtype=torch.int64),
                          height=torch.full((n,), height, dtype=torch.int64))
        scenes.append(Scene(key, cameras, chunk=path, example=e))
    return scenes


def read_transforms_scene(path: Path) -> Scene:
    """A scene from a nerfstudio ``transforms.json``; images are found the way the converter finds them."""
    cameras = read_transforms([path])
    frames = json.loads(path.read_text())["frames"]
    parents = [resolve_image(str(f["file_path"]), path.parent, None).parent for f in frames]
    return Scene(path.parent.name, cameras, folder=Path(os.path.commonpath(parents)))


def read_colmap_scene(folder: Path) -> Scene:
    from twoxplat.io.colmap import read_model

    return Scene(folder.name, read_model(folder).cameras, folder=folder / "images")


def _is_colmap_workspace(folder: Path) -> bool:
    return (folder / "images").is_dir() and any((folder / s).is_dir() for s in ("sparse/0", "sparse"))


def _discover(root: Path, fmt: str) -> list[Scene]:
    if fmt == "dl3dv":
        return [Scene(*read_opencv_cameras(p), folder=p.parent) for p in sorted(root.rglob(DL3DV_CAMERAS))]
    if fmt == "re10k":
        chunks = [root] if root.is_file() else sorted(root.glob("*.torch")) or sorted(root.rglob("*.torch"))
        return [s for c in chunks for s in read_re10k_chunk(c)]
    if fmt == "nerfstudio":
        return [read_transforms_scene(p) for p in sorted(root.rglob("transforms.json"))]
    folders = [root] if _is_colmap_workspace(root) else sorted(p for p in root.iterdir() if _is_colmap_workspace(p))
    return [read_colmap_scene(f) for f in folders]


def valid_cameras(cameras: Cameras) -> bool:
    """The official loader's checks: finite poses, det(R) = 1 (±1e-3) and translations ≤ 1e3."""
    R, t = cameras.w2c[:, :3, :3], invert_se3(cameras.w2c)[:, :3, 3]
    det = torch.linalg.det(R)
    return bool(torch.isfinite(cameras.w2c).all() and (det - 1).abs().max() < 1e-3
                and t.abs().max() <= MAX_TRANSLATION)


def find_scenes(root: str | os.PathLike, fmt: str = "auto", scene_list: Sequence[str] | None = None) -> list[Scene]:
    """All usable scenes under ``root`` (see the module docstring), optionally only those named in ``scene_list``."""
    root = Path(root)
    if fmt not in FORMATS:
        raise UsageError(f"--format {fmt}: expected one of {', '.join(FORMATS)}")
    if not root.exists():
        raise bad_input(root, "dataset not found")
    scenes: list[Scene] = []
    for candidate in (FORMATS[1:] if fmt == "auto" else (fmt,)):
        if candidate == "re10k" and root.is_file() and root.suffix != ".torch":
            continue
        if root.is_file() and candidate != "re10k":
            continue
        scenes = _discover(root, candidate)
        if scenes:
            fmt = candidate
            break
    if not scenes:
        raise bad_input(root, f"no scenes found (layouts tried: {fmt if fmt != 'auto' else ', '.join(FORMATS[1:])})")
    if scene_list is not None:
        wanted = set(scene_list)
        scenes = [s for s in scenes if s.name in wanted]
        if not scenes:
            raise bad_input(root, "none of the scenes of the scene list are in this dataset")
    good = [s for s in scenes if valid_cameras(s.cameras)]
    if len(good) < len(scenes):
        console.warn(f"{len(scenes) - len(good)} scene(s) skipped: invalid cameras (non-finite, det(R) != 1 or "
                     f"|t| > {MAX_TRANSLATION:g})")
    if not good:
        raise bad_input(root, "no scene with valid cameras")
    console.log(f"dataset: {len(good)} {fmt} scene(s) in {root}")
    return good


def read_scene_list(path: str | os.PathLike) -> list[str]:
    """Scene names, one per line (``src/data/dl3dv_{train,test}.txt``); blank lines and ``#`` comments skipped."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        raise bad_input(path, f"cannot read the scene list ({err.strerror})") from None
    return [ln.strip() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]


# -------------------------------------------------------------------------------------------- sampling
@dataclass(frozen=True)
class ViewSetting:
    """One entry of the mixed view-count schedule: context views, targets, scenes per batch, frame window."""

    inputs: int
    targets: int
    batch: int
    window: tuple[int, int]


#: DL3DV 224² schedule of the official code and paper (REFERENCE §5.3).
DL3DV_SETTINGS = (
    ViewSetting(6, 6, 4, (30, 50)), ViewSetting(12, 6, 2, (50, 100)),
    ViewSetting(24, 6, 1, (100, 150)), ViewSetting(32, 1, 1, (150, 200)),
)


def parse_settings(inputs: str, targets: str, batch: str, windows: str) -> tuple[ViewSetting, ...]:
    """Comma-separated lists of equal length (``"6,12"``, ``"6,6"``, ``"4,2"``, ``"30-50,50-100"``)."""
    try:
        v = [int(x) for x in inputs.split(",")]
        t = [int(x) for x in targets.split(",")]
        b = [int(x) for x in batch.split(",")]
        w = [tuple(int(y) for y in x.split("-")) for x in windows.split(",")]
    except ValueError:
        raise UsageError(f"view settings {inputs!r}/{targets!r}/{batch!r}/{windows!r}: expected comma-separated "
                         "integers and LO-HI windows") from None
    if not (len(v) == len(t) == len(b) == len(w)) or any(len(x) != 2 or x[0] > x[1] or x[0] < 1 for x in w):
        raise UsageError("--views, --targets, --batch and --window need the same number of entries; windows LO-HI")
    if any(x < 1 for x in v + t + b):
        raise UsageError("view counts, target counts and batch sizes must be positive")
    return tuple(ViewSetting(*s) for s in zip(v, t, b, w))


def _generator(*keys: int) -> torch.Generator:
    seed = 0
    for k in keys:
        seed = (seed * 1_000_003 + int(k)) % (2**63 - 1)
    return torch.Generator().manual_seed(seed)


def _randint(lo: int, hi: int, g: torch.Generator) -> int:
    """Uniform integer in ``[lo, hi]``."""
    return lo + int(torch.randint(hi - lo + 1, (1,), generator=g))


def sample_views(num_frames: int, setting: ViewSetting, g: torch.Generator, reverse_prob: float = 0.5,
                 target_has_input: bool = True) -> tuple[list[int], list[int]]:
    """Context and target frame indices for one scene.

    A window length is drawn uniformly in ``setting.window`` (capped at ``num_frames - 1``) and placed uniformly;
    contexts are the rounded linspace over it, reversed with probability ``reverse_prob``; targets are distinct
    random frames of the window (they may be context frames unless ``target_has_input`` is False).
    """
    lo, hi = setting.window
    length = min(_randint(lo, hi, g), num_frames - 1)
    start = _randint(0, num_frames - 1 - length, g)
    context = [int(round(x)) for x in np.linspace(start, start + length, setting.inputs)]
    if float(torch.rand((), generator=g)) < reverse_prob:
        context = context[::-1]
    pool = torch.arange(start, start + length + 1)
    if not target_has_input:
        pool = pool[~torch.isin(pool, torch.tensor(context))]
    if len(pool) >= setting.targets:
        targets = pool[torch.randperm(len(pool), generator=g)[: setting.targets]]
    else:
        targets = pool[torch.randint(len(pool), (setting.targets,), generator=g)]
    return context, targets.tolist()


class FrameWindowSampler:
    """Stateless per step: step ``s`` of rank ``r`` always gives the same batch, so resuming needs no data state.

    Each step draws one :class:`ViewSetting` (shared by all ranks), then ``setting.batch`` scenes uniformly (with
    replacement, per rank) among those with at least ``setting.inputs`` frames, then :func:`sample_views` per scene.
    """

    def __init__(self, scenes: list[Scene], settings: Sequence[ViewSetting], size: int, seed: int = 0,
                 rank: int = 0, reverse_prob: float = 0.5, target_has_input: bool = True) -> None:
        self.scenes, self.settings, self.size = scenes, tuple(settings), size
        self.seed, self.rank = seed, rank
        self.reverse_prob, self.target_has_input = reverse_prob, target_has_input
        self.eligible = [[i for i, s in enumerate(scenes) if len(s) >= max(st.inputs, 2)] for st in self.settings]
        if not any(self.eligible):
            most = max(len(s) for s in scenes)
            raise UsageError(f"no scene has enough frames for any view setting (largest scene: {most} frames; "
                             f"settings need {', '.join(str(st.inputs) for st in self.settings)})")

    def plan(self, step: int) -> tuple[ViewSetting, list[tuple[int, list[int], list[int]]]]:
        """``(setting, [(scene index, context frames, target frames), ...])`` of one step."""
        usable = [k for k, e in enumerate(self.eligible) if e]
        k = usable[int(torch.randint(len(usable), (1,), generator=_generator(self.seed, step)))]
        setting, eligible = self.settings[k], self.eligible[k]
        g = _generator(self.seed, step, self.rank + 1)
        items = []
        for _ in range(setting.batch):
            scene = eligible[int(torch.randint(len(eligible), (1,), generator=g))]
            items.append((scene, *sample_views(len(self.scenes[scene]), setting, g, self.reverse_prob,
                                               self.target_has_input)))
        return setting, items

    def batch(self, step: int) -> Batch:
        _, items = self.plan(step)
        return collate([load_sample(self.scenes[s], ctx, tgt, self.size) for s, ctx, tgt in items])


@dataclass
class Sample:
    """One scene's views at the model resolution."""

    name: str
    images: Tensor  # [V+T, 3, S, S]
    c2w: Tensor  # [V+T, 4, 4] float32
    fxfycxcy: Tensor  # [V+T, 4] float32
    index: Tensor  # [V+T] int64
    num_context: int


def _frame_K(scene: Scene, i: int, image: np.ndarray) -> Tensor:
    """The camera of frame ``i`` for the stored ``image`` (rescaled when the image is a uniformly resized copy)."""
    K = scene.cameras.K[i]
    w, h = int(scene.cameras.width[i]), int(scene.cameras.height[i])
    H, W = image.shape[:2]
    if (H, W) == (h, w):
        return K
    sx, sy = W / w, H / h
    if abs(sx - sy) * max(w, h) > 1.5:
        where = scene.folder / scene.cameras.names[i] if scene.folder else scene.name
        raise size_mismatch(where, (W, H), (w, h), " (not a uniformly resized copy)")
    return scale_intrinsics(K, sx, sy)


def load_sample(scene: Scene, context: list[int], targets: list[int], size: int) -> Sample:
    """Decode and preprocess (:func:`resize_crop`) the context then target frames of ``scene``."""
    frames = list(context) + list(targets)
    images, Ks = [], []
    for i in frames:
        pixels = scene.image(i)
        chw, K, _ = resize_crop(pixels, _frame_K(scene, i, pixels), size)
        images.append(chw)
        Ks.append(K)
    K = torch.stack(Ks)
    fxfycxcy = torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], dim=-1).float()
    c2w = invert_se3(scene.cameras.w2c[frames]).float()
    return Sample(scene.name, torch.stack(images), c2w, fxfycxcy, torch.tensor(frames), len(context))


def collate(samples: list[Sample]) -> Batch:
    V = samples[0].num_context

    def stack(attr: str, part: slice) -> Tensor:
        return torch.stack([getattr(s, attr)[part] for s in samples])

    ctx, tgt = slice(0, V), slice(V, None)
    return Batch(context_images=stack("images", ctx), target_images=stack("images", tgt),
                 context_c2w=stack("c2w", ctx), target_c2w=stack("c2w", tgt),
                 context_fxfycxcy=stack("fxfycxcy", ctx), target_fxfycxcy=stack("fxfycxcy", tgt),
                 scenes=[s.name for s in samples], context_index=stack("index", ctx), target_index=stack("index", tgt))


__all__ = ["Scene", "ViewSetting", "DL3DV_SETTINGS", "FrameWindowSampler", "find_scenes", "parse_settings",
           "read_scene_list", "sample_views", "load_sample", "collate"]
