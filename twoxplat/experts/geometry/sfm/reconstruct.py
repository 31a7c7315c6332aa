"""Classical structure from motion with pycolmap (COLMAP 4), run in-process on the CPU.

The building blocks of ``2xplat poses --expert sfm`` and of the multi-view tracks the learned backend needs:

* :func:`reconstruct`: SIFT -> exhaustive or sequential matching -> incremental (or, with a focal prior, global)
  mapping; returns the largest model. REFERENCE.md §11: GLOMAP without a focal prior collapses camera centres,
  so it is refused, and every model is checked for that collapse.
* :func:`triangulate`: multi-view points (real tracks) for *given* cameras, e.g. predicted ones.
* :func:`bundle_adjust`: refine a reconstruction with tracks (points only, poses, intrinsics).

Every COLMAP database lives in a temporary folder that is removed afterwards; images are read from their folder by
their relative names, which become the COLMAP ``NAME`` unchanged. Cameras are pinhole with the principal point
fixed at the image centre unless intrinsics are given (COLMAP does not refine it by default: it is poorly
constrained). Determinism: the same seed gives the same model, because every RANSAC and the mapper are seeded.
Progress: each step is a :func:`twoxplat.console.progress` report as pycolmap lets us follow it (features: images,
incremental mapping: registered images, via its callbacks; matching and global mapping: elapsed time only), while
pycolmap's own log stays at ``log_level`` (in mapping, whose failure is reported as one error line, only ``info``).
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, Sequence

import numpy as np
import pycolmap

from twoxplat import console
from twoxplat.errors import ReconstructionError, UsageError, bad_input
from twoxplat.io.images import size_mismatch, verify_images

if TYPE_CHECKING:  # torch stays unimported for classical SfM
    from twoxplat.cameras import Cameras

#: Exhaustive matching up to this many images, sequential matching beyond (``matcher="auto"``).
MAX_EXHAUSTIVE_IMAGES = 50
#: Fewer registered images than this is a failed reconstruction.
MIN_REGISTERED = 2
#: A camera whose nearest other camera is closer than this fraction of the extent is "collapsed".
COLLAPSE_DISTANCE_RATIO = 0.01

MATCHERS = ("auto", "exhaustive", "sequential")
MAPPERS = ("incremental", "global")
CAMERA_MODES = ("auto", "single", "per-image")
#: Camera models SfM can estimate (COLMAP's names; the first two have no distortion).
CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_RADIAL_FISHEYE",
                 "RADIAL_FISHEYE", "OPENCV_FISHEYE")
GLOBAL_NEEDS_FOCAL_PRIOR = (
    "--mapper global needs a focal prior (--intrinsics, or EXIF focal lengths with --focal-prior): without one "
    "GLOMAP collapses the camera centres; use --mapper incremental"
)
_LOG_LEVELS = {"info": 0, "warning": 1, "error": 2}
_GLOG_FATAL = 3  # minloglevel that hides everything short of a crash
#: Feature extraction runs in batches sized to take about this long, so that progress moves; each pycolmap call
#: costs ~0.1 s of set-up, and per-image features do not depend on the batching (measured: identical databases).
EXTRACTION_UPDATE_S = 2.0


@dataclass
class SfMOptions:
    """Options of the classical backend (COLMAP defaults unless stated).

    Attributes:
        camera_mode: ``single`` (one shared camera, the ``auto`` choice) or ``per-image``.
        intrinsics: known ``(fx, fy, cx, cy)`` in pixels of the stored images, held fixed (a PINHOLE camera); None
            to estimate a ``camera_model`` with the principal point at the image centre.
        camera_model: the COLMAP camera model estimated without ``intrinsics`` (:data:`CAMERA_MODELS`;
            SIMPLE_RADIAL, COLMAP's default, models the lens distortion of most photos).
        focal_prior: trust EXIF focal lengths as priors (COLMAP's default). The global mapper needs one.
        matcher: ``exhaustive``, ``sequential`` (names sorted in capture order) or ``auto`` (exhaustive up to
            :data:`MAX_EXHAUSTIVE_IMAGES` images).
        sequential_overlap: neighbours matched per image by the sequential matcher (plus quadratic ones).
        vocab_tree: a COLMAP vocabulary-tree file; enables loop detection in sequential matching.
        mapper: ``incremental`` or ``global`` (GLOMAP, only with a focal prior).
        max_image_size: SIFT works at most at this image side (keypoints are mapped back); None: COLMAP default.
        max_num_features: SIFT features per image.
        mask_path: a folder of keep masks, ``<name>.png`` per image (:mod:`twoxplat.io.masks`, checked by the caller):
            no feature is extracted where the mask is black (COLMAP's ``ImageReaderOptions.mask_path``).
        seed: seeds every RANSAC and the mapper.
        num_threads: CPU threads (-1: one, which keeps a seed reproducible; more is faster but not bit-stable).
        log_level: pycolmap's own log, ``info``, ``warning`` or ``error``.
    """

    camera_mode: str = "auto"
    intrinsics: tuple[float, float, float, float] | None = None
    camera_model: str = "SIMPLE_RADIAL"
    focal_prior: bool = True
    matcher: str = "auto"
    sequential_overlap: int = 10
    vocab_tree: Path | None = None
    mapper: str = "incremental"
    max_image_size: int | None = None
    max_num_features: int = 8192
    mask_path: str | Path | None = None
    seed: int = 0
    num_threads: int = -1
    log_level: str = "warning"

    def __post_init__(self) -> None:
        for name, value, allowed in (
            ("camera_mode", self.camera_mode, CAMERA_MODES), ("matcher", self.matcher, MATCHERS),
            ("mapper", self.mapper, MAPPERS), ("log_level", self.log_level, tuple(_LOG_LEVELS)),
        ):
            if value not in allowed:
                raise UsageError(f"--{name.replace('_', '-')} {value}: expected one of {', '.join(allowed)}")
        if self.intrinsics is not None and (len(self.intrinsics) != 4 or min(self.intrinsics[:2]) <= 0):
            raise UsageError(f"--intrinsics {self.intrinsics}: expected fx,fy,cx,cy with positive focal lengths")
        if self.mapper == "global" and self.intrinsics is None and not self.focal_prior:
            raise UsageError(GLOBAL_NEEDS_FOCAL_PRIOR)  # known before any work; EXIF only after extraction


@dataclass
class SfMResult:
    """The largest model of a classical reconstruction.

    Attributes:
        reconstruction: registered images with PINHOLE cameras, 3D points with multi-view tracks, in COLMAP's
            arbitrary world frame and scale.
        names: the input image names, in input order; ``registered``: those with a pose, in input order.
        num_models: how many separate models the mapper produced (only the largest is kept).
        matcher, mapper: what actually ran; ``num_pairs``: geometrically verified image pairs.
        timings: seconds per step (``extract``, ``match``, ``map``).
    """

    reconstruction: pycolmap.Reconstruction
    names: list[str]
    registered: list[str]
    num_models: int
    matcher: str
    mapper: str
    num_pairs: int
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def mean_reprojection_error(self) -> float:
        """Mean reprojection error in pixels over all track observations."""
        return float(self.reconstruction.compute_mean_reprojection_error())


# ------------------------------------------------------------------------------------------------ plumbing
@contextlib.contextmanager
def native_stderr() -> Iterator[list[str]]:
    """Collect what native code writes to file descriptor 2 inside the block (Python's ``sys.stderr`` is not
    affected); the list is filled when the block ends."""
    lines: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            lines += [line for line in sink.read().decode(errors="replace").splitlines() if line.strip()]


@contextlib.contextmanager
def pycolmap_log(level: str | int) -> Iterator[None]:
    """Show pycolmap's (glog) messages from ``level`` (a name or a glog level) up inside the block, then restore the
    previous level."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = _LOG_LEVELS[level] if isinstance(level, str) else level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def _num_threads(requested: int) -> int:
    # Default to one thread: with several, pycolmap's results for one seed depend on thread scheduling (measured:
    # two runs in one process gave different focal lengths), and the same seed must give the same model.
    return requested if requested > 0 else 1


def _camera_mode(options: SfMOptions) -> pycolmap.CameraMode:
    return pycolmap.CameraMode.PER_IMAGE if options.camera_mode == "per-image" else pycolmap.CameraMode.SINGLE


def _verification_options(seed: int) -> pycolmap.TwoViewGeometryOptions:
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    return verification


def _db_images(database: Path) -> list[pycolmap.Image]:
    with pycolmap.Database.open(database) as db:
        return list(db.read_all_images())


# -------------------------------------------------------------------------------------------- the steps
def _extract_in_batches(database: Path, image_dir: Path, names: list[str], mode: pycolmap.CameraMode,
                        reader: pycolmap.ImageReaderOptions, extraction: pycolmap.FeatureExtractionOptions) -> None:
    """``pycolmap.extract_features`` over ``names`` in batches of about :data:`EXTRACTION_UPDATE_S` each, with a
    progress report over the images (one call would report nothing until the end)."""
    done, batch = 0, 1
    with console.progress("sfm: SIFT features", total=len(names), unit="images") as advance:
        while done < len(names):
            start = time.perf_counter()
            chunk = names[done:done + batch]
            pycolmap.extract_features(database, image_dir, image_names=chunk, camera_mode=mode,
                                      reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
            read = {im.name for im in _db_images(database)}
            for name in chunk:
                if name not in read:
                    raise bad_input(image_dir / name,
                                    "pycolmap could not read this image (corrupt or unsupported format)")
            if mode == pycolmap.CameraMode.SINGLE and done == 0:
                with pycolmap.Database.open(database) as db:  # later batches share the first batch's camera
                    reader.existing_camera_id = db.read_all_cameras()[0].camera_id
            done += len(chunk)
            advance(len(chunk))
            seconds_per_image = (time.perf_counter() - start) / len(chunk)
            batch = max(1, int(EXTRACTION_UPDATE_S / max(seconds_per_image, 1e-3)))


def extract_features(database: Path, image_dir: Path, names: Sequence[str], options: SfMOptions) -> None:
    """SIFT keypoints of ``image_dir/name`` for every name into ``database``, with their cameras.

    Known intrinsics give fixed PINHOLE cameras; otherwise ``options.camera_model`` cameras (principal point at
    the centre, no distortion), their focal length initialised from EXIF or COLMAP's 1.2 × max(W, H). Raises :class:`BadInputError` naming an image
    that does not decode completely (:func:`twoxplat.io.images.verify_images`) or that pycolmap could not read.
    """
    # pycolmap extracts features from a truncated JPEG without complaint; refuse what every other stage refuses.
    verify_images(image_dir, names)
    reader = pycolmap.ImageReaderOptions()
    if options.mask_path is not None:
        reader.mask_path = str(options.mask_path)
    if options.intrinsics is not None:
        reader.camera_model = "PINHOLE"
        reader.camera_params = ",".join(repr(float(v)) for v in options.intrinsics)
    else:
        reader.camera_model = options.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = _num_threads(options.num_threads)
    extraction.sift.max_num_features = options.max_num_features
    if options.max_image_size:
        extraction.max_image_size = options.max_image_size
    _extract_in_batches(database, image_dir, list(names), _camera_mode(options), reader, extraction)
    if not options.focal_prior:
        with pycolmap.Database.open(database) as db:
            for cam in db.read_all_cameras():
                if cam.has_prior_focal_length:
                    cam.has_prior_focal_length = False
                    db.update_camera(cam)


def has_focal_priors(database: Path) -> bool:
    """True when every camera in ``database`` has a prior focal length (given intrinsics or EXIF)."""
    with pycolmap.Database.open(database) as db:
        return all(cam.has_prior_focal_length for cam in db.read_all_cameras())


def match_features(database: Path, num_images: int, options: SfMOptions) -> tuple[str, int]:
    """Match and geometrically verify image pairs; returns ``(matcher used, number of verified pairs)``."""
    matcher = options.matcher
    if matcher == "auto":
        matcher = "exhaustive" if num_images <= MAX_EXHAUSTIVE_IMAGES else "sequential"
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = _num_threads(options.num_threads)
    common = dict(matching_options=matching, verification_options=_verification_options(options.seed),
                  device=pycolmap.Device.cpu)
    # pycolmap matches and verifies all pairs in one call without reporting progress: the bar shows elapsed time.
    with console.progress(f"sfm: {matcher} matching", unit="verified pairs") as advance:
        if matcher == "exhaustive":
            pycolmap.match_exhaustive(database, **common)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = options.sequential_overlap
            pairing.num_threads = matching.num_threads
            if options.vocab_tree is not None:
                if not Path(options.vocab_tree).is_file():
                    raise bad_input(options.vocab_tree, "vocabulary tree file not found")
                pairing.loop_detection = True
                pairing.vocab_tree_path = str(options.vocab_tree)
            pycolmap.match_sequential(database, pairing_options=pairing, **common)
        with pycolmap.Database.open(database) as db:
            num_pairs = int(db.num_verified_image_pairs())
        advance(num_pairs)
    return matcher, num_pairs


def _incremental_options(options: SfMOptions) -> pycolmap.IncrementalPipelineOptions:
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.random_seed = options.seed
    mapping.num_threads = _num_threads(options.num_threads)
    mapping.min_model_size = MIN_REGISTERED  # keep small models: the caller decides what is enough
    if options.intrinsics is not None:
        mapping.ba_refine_focal_length = False
        mapping.ba_refine_extra_params = False
        mapping.mapper.abs_pose_refine_focal_length = False
        mapping.mapper.abs_pose_refine_extra_params = False
    return mapping


def _global_options(options: SfMOptions) -> pycolmap.GlobalPipelineOptions:
    mapping = pycolmap.GlobalPipelineOptions()
    mapping.random_seed = options.seed
    mapping.num_threads = _num_threads(options.num_threads)
    mapping.min_model_size = MIN_REGISTERED
    mapping.mapper.global_positioning.use_gpu = False  # the pycolmap wheel is CPU-only; avoids a warning
    mapping.mapper.bundle_adjustment.ceres.use_gpu = False
    if options.intrinsics is not None:
        mapping.mapper.bundle_adjustment.refine_focal_length = False
        mapping.mapper.bundle_adjustment.refine_extra_params = False
    return mapping


def _registration_callbacks(advance: console.Advance) -> dict:
    """pycolmap's incremental-mapping callbacks, advancing ``advance`` to the largest model's registered images
    (an initial pair registers two images, each next image one; a failed model is followed by a new pair)."""
    models: list[int] = []

    def report() -> None:
        advance(max(models) - advance.done, status=f"model {len(models)}" if len(models) > 1 else None)

    def initial_pair() -> None:
        models.append(2)
        report()

    def next_image() -> None:
        models[-1] += 1
        report()

    return {"initial_image_pair_callback": initial_pair, "next_image_callback": next_image}


def map_largest(
    database: Path, image_dir: Path, work_dir: Path, options: SfMOptions
) -> tuple[pycolmap.Reconstruction, int]:
    """Run the mapper on ``database``; return the model with the most registered images and the model count.

    Raises :class:`ReconstructionError` when no model could be started (no well-matched initial pair).
    """
    out = Path(work_dir) / "models"
    out.mkdir(parents=True, exist_ok=True)
    num_images = len(_db_images(database))
    # pycolmap logs a failed mapping as an error ("Failed to create any sparse model"); the ReconstructionError
    # below says it in one line, so only --debug (info) shows pycolmap's own messages here.
    with pycolmap_log(options.log_level if options.log_level == "info" else _GLOG_FATAL), \
            console.progress(f"sfm: {options.mapper} mapping", total=num_images, unit="registered images") as advance:
        if options.mapper == "global":  # GLOMAP has no callbacks: the count arrives at the end
            models = pycolmap.global_mapping(database, image_dir, out, options=_global_options(options))
        else:
            models = pycolmap.incremental_mapping(database, image_dir, out, options=_incremental_options(options),
                                                  **_registration_callbacks(advance))
        models = [m for m in models.values() if m.num_reg_images() > 0]
        registered = max((m.num_reg_images() for m in models), default=0)
        advance(registered - advance.done,
                status=f"{len(models)} models, the largest shown" if len(models) > 1 else None)
    if not models:
        raise ReconstructionError(
            f"{image_dir}: SfM found no initial image pair (the images may not overlap, be too blurry or "
            "textureless; try more images or --expert da3)"
        )
    largest = max(models, key=lambda m: (m.num_reg_images(), m.num_points3D()))
    return largest, len(models)


def to_pinhole(rec: pycolmap.Reconstruction) -> None:
    """Turn every SIMPLE_PINHOLE camera of ``rec`` into the equivalent PINHOLE camera (in place); cameras with
    distortion stay as they are."""
    for cam in rec.cameras.values():
        if cam.model_name == "SIMPLE_PINHOLE":
            f, cx, cy = cam.params
            cam.model = pycolmap.CameraModelId.PINHOLE
            cam.params = [f, f, cx, cy]


def registered_names(rec: pycolmap.Reconstruction) -> set[str]:
    return {im.name for im in rec.images.values() if im.has_pose}


def registered_centers(rec: pycolmap.Reconstruction, names: Sequence[str]) -> np.ndarray:
    """``[N, 3]`` camera centres of the images ``names`` of ``rec`` (world frame of ``rec``)."""
    by_name = {im.name: im for im in rec.images.values()}
    return np.stack([by_name[n].projection_center() for n in names])


def check_camera_spread(rec: pycolmap.Reconstruction, names: Sequence[str]) -> None:
    """Raise :class:`ReconstructionError` when most cameras sit on top of another one (a collapsed model).

    A camera is collapsed when its nearest other camera is closer than :data:`COLLAPSE_DISTANCE_RATIO` of the
    largest distance between two cameras (REFERENCE.md §11: GLOMAP without a focal prior does this while its
    reprojection error still looks fine).
    """
    if len(names) < 3:
        return
    c = registered_centers(rec, names)
    d = np.linalg.norm(c[:, None] - c[None], axis=-1)
    extent = d.max()
    np.fill_diagonal(d, np.inf)
    collapsed = d.min(axis=1) < COLLAPSE_DISTANCE_RATIO * extent if extent > 0 else np.ones(len(c), bool)
    if collapsed.mean() > 0.5:
        raise ReconstructionError(
            f"SfM model is degenerate: {int(collapsed.sum())}/{len(c)} camera centres coincide (a known failure "
            "of global mapping without a focal prior; use the incremental mapper or give --intrinsics)"
        )


# ----------------------------------------------------------------------------------------------- entries
def reconstruct(image_dir: str | Path, names: Sequence[str], options: SfMOptions | None = None) -> SfMResult:
    """Classical SfM of ``image_dir/name`` for ``names`` (all of one size); keeps the largest model.

    Returns an :class:`SfMResult` whose reconstruction has ``options.camera_model`` cameras (PINHOLE for a
    pinhole model). Raises :class:`ReconstructionError`
    when fewer than :data:`MIN_REGISTERED` images register or the model is degenerate, :class:`UsageError` for
    ``mapper="global"`` without focal priors.
    """
    options = options or SfMOptions()
    image_dir, names = Path(image_dir), list(names)
    timings: dict[str, float] = {}
    pycolmap.set_random_seed(options.seed)
    with pycolmap_log(options.log_level), tempfile.TemporaryDirectory(prefix="2xplat-sfm-") as tmp:
        database = Path(tmp) / "database.db"
        start = time.perf_counter()
        extract_features(database, image_dir, names, options)
        timings["extract"] = time.perf_counter() - start
        if options.mapper == "global" and not has_focal_priors(database):
            raise UsageError(GLOBAL_NEEDS_FOCAL_PRIOR)
        start = time.perf_counter()
        matcher, num_pairs = match_features(database, len(names), options)
        timings["match"] = time.perf_counter() - start
        start = time.perf_counter()
        rec, num_models = map_largest(database, image_dir, Path(tmp), options)
        timings["map"] = time.perf_counter() - start
    registered = [n for n in names if n in registered_names(rec)]
    if len(registered) < MIN_REGISTERED:
        raise ReconstructionError(
            f"{image_dir}: only {len(registered)} of {len(names)} images registered (need {MIN_REGISTERED})"
        )
    check_camera_spread(rec, registered)
    to_pinhole(rec)
    return SfMResult(
        reconstruction=rec, names=names, registered=registered, num_models=num_models, matcher=matcher,
        mapper=options.mapper, num_pairs=num_pairs, timings=timings,
    )


def _set_database_cameras(database: Path, cameras: Cameras, image_dir: Path) -> dict[str, pycolmap.Image]:
    """Give each database image the PINHOLE intrinsics of its view in ``cameras``; returns the images by name."""
    images = {im.name: im for im in _db_images(database)}
    with pycolmap.Database.open(database) as db:
        for i, name in enumerate(cameras.names):
            cam = db.read_camera(images[name].camera_id)
            if (cam.width, cam.height) != (int(cameras.width[i]), int(cameras.height[i])):
                raise size_mismatch(image_dir / name, (cam.width, cam.height),
                                    (int(cameras.width[i]), int(cameras.height[i])))
            K = cameras.K[i].numpy()
            cam.model = pycolmap.CameraModelId.PINHOLE
            cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
            cam.has_prior_focal_length = True
            db.update_camera(cam)
    return images


def triangulate(
    cameras: Cameras, image_dir: str | Path, options: SfMOptions | None = None
) -> pycolmap.Reconstruction:
    """Multi-view 3D points for fixed, given cameras (e.g. predicted ones), with real SIFT tracks.

    Args:
        cameras: the views; ``names`` are paths relative to ``image_dir``, ``K`` at the stored image size,
            ``w2c`` ``[N, 4, 4]`` OpenCV world-to-camera in any world frame.
        options: matcher, threads, seed and log level are used (``camera_mode`` is per-image here: each view
            keeps its own intrinsics).
    Returns:
        A reconstruction with the given poses and PINHOLE intrinsics (unchanged), points in the same world
        frame, each seen by at least two images, so that COLMAP's bundle adjuster can refine them.
    """
    options = options or SfMOptions()
    image_dir = Path(image_dir)
    per_image = replace(options, camera_mode="per-image", intrinsics=None)
    pycolmap.set_random_seed(options.seed)
    with pycolmap_log(options.log_level), tempfile.TemporaryDirectory(prefix="2xplat-tri-") as tmp:
        database = Path(tmp) / "database.db"
        extract_features(database, image_dir, cameras.names, per_image)
        db_images = _set_database_cameras(database, cameras, image_dir)
        match_features(database, len(cameras), per_image)
        rec = pycolmap.Reconstruction()
        with pycolmap.Database.open(database) as db:
            for i, name in enumerate(cameras.names):
                im = db_images[name]
                rec.add_camera_with_trivial_rig(db.read_camera(im.camera_id))
                pose = pycolmap.Rigid3d(np.ascontiguousarray(cameras.w2c[i, :3, :].numpy(), dtype=np.float64))
                rec.add_image_with_trivial_frame(
                    pycolmap.Image(name=name, camera_id=im.camera_id, image_id=im.image_id), pose
                )
        mapping = _incremental_options(per_image)
        out = Path(tmp) / "triangulated"
        out.mkdir()
        rec = pycolmap.triangulate_points(rec, database, image_dir, out, options=mapping)
    return rec


def bundle_adjust(
    rec: pycolmap.Reconstruction, *, refine_poses: bool = True, refine_focal_length: bool = False,
    refine_principal_point: bool = False, log_level: str = "warning",
) -> float:
    """Bundle-adjust ``rec`` in place (points always; poses and intrinsics on request).

    Refining poses leaves the gauge (frame and scale) to COLMAP; re-anchor the model afterwards. Returns the
    mean reprojection error in pixels afterwards.
    """
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_rig_from_world = refine_poses
    ba.refine_focal_length = refine_focal_length
    ba.refine_principal_point = refine_principal_point
    ba.refine_extra_params = False
    ba.print_summary = False
    # pycolmap's bundle adjustment logs (and Ceres warns) to the process's stderr whatever the glog flags say: keep
    # those lines, and show them only at --debug's log level
    with pycolmap_log(log_level), native_stderr() as lines:
        pycolmap.bundle_adjustment(rec, ba)
    if log_level == "info":
        for line in lines:
            console.log(f"pycolmap: {line}")
    return float(rec.compute_mean_reprojection_error())
