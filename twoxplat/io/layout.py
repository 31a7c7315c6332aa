"""Names of the files other tools also write into our output folders, so ``--overwrite`` may replace them.

Kept free of torch: the SfM path imports it.
"""

from __future__ import annotations

from pathlib import PurePosixPath

#: The files of a COLMAP sparse model (COLMAP 3 and 4, text or binary).
COLMAP_MODEL_STEMS = ("cameras", "images", "points3D", "rigs", "frames")


def output_name(image_name: str, suffix: str = ".png") -> str:
    """``sub/IMG_01.JPG`` -> ``sub/IMG_01.png``: a file made for an image (its render, its depth map) keeps the image's
    relative path and stem, whichever stage makes it."""
    return str(PurePosixPath(image_name).with_suffix(suffix))


def model_file(relative: str) -> bool:
    """Whether ``relative`` (a path inside a model folder) is a file of a COLMAP sparse model."""
    path = PurePosixPath(relative)
    return len(path.parts) == 1 and path.stem in COLMAP_MODEL_STEMS and path.suffix in (".bin", ".txt")


#: The kinds of output folder, as their manifests name them: ``--overwrite`` replaces a folder of its own kind only.
RENDERS, REFINED, MODEL, DEPTH, EXAMPLE = "renders", "refined", "colmap model", "depth maps", "example scene"
FRAMES = "video frames"
UNDISTORTED = "undistorted workspace"
