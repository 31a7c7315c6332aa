"""The hostile-input table of issue 9: every bad input, option or environment fault is one clean line, the
documented exit code, and nothing lost or half-written.

Each case asserts what a user sees and what is left on disk: the exit code (``twoxplat.errors``), one line on
stderr starting with ``2xplat: error:`` that names the file or option and the problem (no traceback, no box), the
output absent or unchanged, no ``.2xplat-tmp.*`` leftovers, the inputs untouched. Case ids read as the table.

Print the table (case | command | exit code | message) with ``python tests/test_hostile_inputs.py``: it runs this
module with ``TWOXPLAT_HOSTILE_TABLE`` set, under which every case's CLI call is recorded as one JSON line.

Read-only output locations are a real read-only tmpfs mount where the process may mount one (root in a container);
elsewhere (or with ``TWOXPLAT_TEST_READONLY=simulated``) ``tempfile.mkstemp``/``mkdtemp`` (the probe of
``twoxplat.io.atomic._writable_location``) are made to fail with EROFS under that folder. The table says which.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
from PIL import Image
from plyfile import PlyData, PlyElement
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.errors import (
    EXIT_BAD_INPUT, EXIT_NOT_AVAILABLE, EXIT_OK, EXIT_OUTPUT_EXISTS, EXIT_USAGE,
)
from twoxplat.gaussians import SH_C0, Gaussians
from twoxplat.io.atomic import TMP_PREFIX
from twoxplat.io.colmap import read_model, write_model
from twoxplat.io.ply import write_ply
from twoxplat.synthetic import make_example

runner = CliRunner()
TABLE_ENV = "TWOXPLAT_HOSTILE_TABLE"
COMMANDS = ("poses", "splat", "refine", "render", "eval", "finetune", "run", "convert")
#: Small and fast: the classical expert on 32-pixel working images for two steps.
SPLAT_FAST = ["--expert", "classical", "--resolution", "32", "--iterations", "2"]


@pytest.fixture(autouse=True)
def _no_weights_from_the_environment(monkeypatch, tmp_path):
    for name in ("TWOXPLAT_DA3_CHECKPOINT", "TWOXPLAT_LPIPS_WEIGHTS", "TWOXPLAT_VGG16_WEIGHTS"):
        monkeypatch.delenv(name, raising=False)


# ------------------------------------------------------------------------------------------------ helpers
def _record(request, args, result, note: str = "") -> None:
    path = os.environ.get(TABLE_ENV)
    if not path:
        return
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("2xplat: error:")]
    warnings = [ln for ln in lines if "warning:" in ln]
    message = (errors or warnings or ["(ok, no message)"])[0]
    case = request.node.originalname.removeprefix("test_")
    if hasattr(request.node, "callspec"):
        case += f"[{request.node.callspec.id}]"
    row = {"case": case + (f" {note}" if note else ""), "command": str(args[0]), "exit": result.exit_code,
           "message": message}
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


@pytest.fixture
def cli(request):
    """``cli(*args, record=True)``: run ``2xplat ARGS`` in-process; the case's call goes into the table."""

    def invoke(*args, record: bool = True, note: str = ""):
        args = [str(a) for a in args]
        result = runner.invoke(app, args)
        if record:
            _record(request, args, result, note)
        return result

    return invoke


def error_line(result, *needles: str) -> str:
    """The one ``2xplat: error:`` line (no traceback, nothing else but log/warning lines), holding ``needles``."""
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    assert "Traceback" not in result.output, result.output
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("2xplat: error:")]
    assert len(errors) == 1, result.output
    stray = [ln for ln in lines if not ln.startswith(("2xplat: error:", "[2xplat]", "warning:"))]
    assert not stray, f"lines besides the error: {stray}\n{result.output}"
    assert "internal error" not in errors[0], errors[0]
    for needle in needles:
        assert needle in errors[0], f"{needle!r} not in {errors[0]!r}"
    return errors[0]


def warning_lines(result) -> list[str]:
    return [ln for ln in result.stderr.splitlines() if "warning:" in ln]


def snapshot(path: Path) -> dict[str, str]:
    """sha256 of every file below ``path`` (hidden ones too) by relative path; a file's own hash."""
    path = Path(path)
    if path.is_file():
        return {".": hashlib.sha256(path.read_bytes()).hexdigest()}
    return {p.relative_to(path).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(path.rglob("*"))}


def leftovers(root: Path, keep: tuple[Path, ...] = ()) -> list[Path]:
    """Temporary entries of 2xplat below ``root`` (other than ``keep``)."""
    return [p for p in Path(root).rglob(f"{TMP_PREFIX}*") if p not in keep]


def dead_pid() -> int:
    """The id of a process that has exited (and been reaped)."""
    proc = subprocess.Popen(["true"])
    proc.wait()
    with pytest.raises(ProcessLookupError):
        os.kill(proc.pid, 0)
    return proc.pid


def copy_scene(world, dest: Path, which: str = "scene") -> Path:
    shutil.copytree(getattr(world, which), dest)
    return dest


def edit_model(model_dir: Path, edit) -> None:
    """Rewrite the text COLMAP model in ``model_dir`` after ``edit(reconstruction)`` (pycolmap keeps values as
    given: non-unit quaternions, zero focal lengths)."""
    rec = pycolmap.Reconstruction(str(model_dir))
    edit(rec)
    for f in model_dir.iterdir():
        if f.suffix in (".txt", ".bin"):
            f.unlink()
    rec.write_text(str(model_dir))


def scale_quaternions(factor: float, names: tuple[str, ...] | None = None):
    def edit(rec):
        for image in rec.images.values():
            if names is not None and image.name not in names:
                continue
            frame = rec.frames[image.frame_id]
            pose = frame.rig_from_world
            q = np.asarray(pose.rotation.quat, dtype=np.float64) * factor  # xyzw
            frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(q), np.asarray(pose.translation))

    return edit


def set_focal(fx: float):
    def edit(rec):
        for cam in rec.cameras.values():
            params = np.asarray(cam.params, dtype=np.float64)
            params[0] = fx
            cam.params = params

    return edit


def write_raw_ply(path: Path, columns: dict[str, np.ndarray]) -> Path:
    """A 3DGS .ply as another tool writes it (any values, NaN included), bypassing our writer's checks."""
    n = len(next(iter(columns.values()))) if columns else 0
    data = np.zeros(n, dtype=[(k, "<f4") for k in columns])
    for k, v in columns.items():
        data[k] = v
    PlyData([PlyElement.describe(data, "vertex")], byte_order="<").write(str(path))
    return path


def gaussian_columns(g: Gaussians) -> dict[str, np.ndarray]:
    cols = {k: g.means[:, i].numpy() for i, k in enumerate("xyz")}
    cols.update({f"f_dc_{i}": g.sh[:, 0, i].numpy() for i in range(3)})
    cols["opacity"] = g.opacity_logits.numpy()
    cols.update({f"scale_{i}": g.log_scales[:, i].numpy() for i in range(3)})
    cols.update({f"rot_{i}": g.quats[:, i].numpy() for i in range(4)})
    return cols


def read_png(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path)).astype(np.int16)


# ------------------------------------------------------------------------------------------------ the world
class World:
    """Shared inputs, built once: a 6-view 48x36 synthetic scene (PNG, text model), the same scene with JPEGs,
    and a .ply of Gaussians on the scene's surface points."""

    root: Path
    scene: Path  # images/*.png, sparse/0
    jpeg: Path  # images/*.jpg, sparse/0 naming them
    ply: Path
    gaussians: Gaussians
    snapshots: dict[str, dict[str, str]]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    w = World()
    w.root = tmp_path_factory.mktemp("hostile")
    w.scene = w.root / "scene"
    make_example(w.scene, num_views=6, size=48)
    model = read_model(w.scene / "sparse" / "0")
    names = model.cameras.names
    points = torch.from_numpy(model.points).float()
    rgb = torch.from_numpy(model.colors).float() / 255.0
    n = len(points)
    w.gaussians = Gaussians(
        means=points, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        log_scales=torch.full((n, 3), math.log(0.04)), opacity_logits=torch.full((n,), 3.0),
        sh=((rgb - 0.5) / SH_C0)[:, None, :], metadata={"producer": "test", "context_views": names[1:]},
    )
    w.ply = write_ply(w.root / "scene.ply", w.gaussians)

    w.jpeg = w.root / "jpeg"
    (w.jpeg / "images").mkdir(parents=True)
    jpg_names = [n.replace(".png", ".jpg") for n in names]
    for png, jpg in zip(names, jpg_names):
        Image.open(w.scene / "images" / png).convert("RGB").save(w.jpeg / "images" / jpg, quality=95)
    write_model(replace(model.cameras, names=jpg_names), w.jpeg / "sparse" / "0", text=True, points=model.points,
                colors=model.colors, camera_mode="single")
    w.snapshots = {k: snapshot(p) for k, p in (("scene", w.scene), ("jpeg", w.jpeg), ("ply", w.ply))}
    return w


@pytest.fixture(autouse=True)
def _shared_inputs_untouched(request):
    """No case may change the shared inputs (they are inputs of nearly every case)."""
    yield
    if "world" in request.fixturenames:
        w = request.getfixturevalue("world")
        for key, path in (("scene", w.scene), ("jpeg", w.jpeg), ("ply", w.ply)):
            assert snapshot(path) == w.snapshots[key], f"the shared input {path} was changed"
        assert not leftovers(w.root), leftovers(w.root)


def _model(w: World) -> Path:
    return w.scene / "sparse" / "0"


# ================================================================== §1 --overwrite never destroys what is not ours
def _render_args(w, out, *extra):
    return ["render", w.ply, "--poses", _model(w), "-o", out, "--backend", "cpu", "--device", "cpu", "-q", *extra]


def _refine_args(w, out, *extra):
    return ["refine", w.ply, "--poses", _model(w), "--images", w.scene / "images", "-o", out, "--targets",
            "0001.png", "--iters", "1", "--size", "0", "--backend", "cpu", "--device", "cpu", "-q", *extra]


def _splat_args(w, out, *extra):
    return ["splat", w.scene / "images", "--poses", _model(w), "-o", out, *SPLAT_FAST, "--device", "cpu", "-q", *extra]


def _eval_args(w, out, *extra):
    return ["eval", "--renders", w.scene / "images", "--images", w.scene / "images", "--no-lpips", "--device", "cpu",
            "-o", out, "-q", *extra]


def _poses_args(w, out, *extra, images=None):
    return ["poses", images or w.scene / "images", "-o", out, "--expert", "sfm", "-q", *extra]


def _run_args(w, out, *extra, images=None):
    return ["run", images or w.scene / "images", "-o", out, "--geometry", "sfm", "--appearance", "classical",
            "--resolution", "32", "--iterations", "2", "--device", "cpu", "-q", *extra]


def _convert_args(w, out, *extra, source=None):
    return ["convert", source or _model(w), "-o", out, "-q", *extra]


def _finetune_args(w, out, *extra, data=None):
    return ["finetune", data or w.scene, "-o", out, "--device", "cpu", "-q", *extra]


@pytest.mark.parametrize("variant", ["jpeg-inputs", "png-inputs-named-like-the-renders"])
def test_render_into_the_scenes_image_folder_is_refused_and_the_photos_survive(world, tmp_path, cli, variant):
    """Issue 9 §1: `render -o f5b/images --overwrite` deleted the input photos. The renders of a model whose images
    are PNGs have the photos' very names: still not files 2xplat wrote."""
    scene = copy_scene(world, tmp_path / "s", "jpeg" if variant == "jpeg-inputs" else "scene")
    before = snapshot(scene / "images")
    args = _render_args(world, scene / "images", "--overwrite")
    args[3] = scene / "sparse" / "0"
    result = cli(*args)
    assert result.exit_code == EXIT_OUTPUT_EXISTS, result.output
    error_line(result, str(scene / "images"), "did not write")
    assert snapshot(scene / "images") == before
    assert not leftovers(tmp_path)


FOREIGN_OUTPUTS = {  # command: (args builder, output folder, where the foreign file lies inside it)
    "render": (_render_args, "renders", "thesis.txt"), "refine": (_refine_args, "refined", "thesis.txt"),
    "poses": (_poses_args, "ws", "sparse/0/thesis.txt"), "convert": (_convert_args, "ws", "sparse/0/thesis.txt"),
}


@pytest.mark.parametrize("command", list(FOREIGN_OUTPUTS))
def test_overwrite_refuses_an_output_folder_holding_a_foreign_file(world, tmp_path, cli, command):
    build, name, foreign = FOREIGN_OUTPUTS[command]
    out = tmp_path / name
    (out / foreign).parent.mkdir(parents=True)
    (out / foreign).write_text("four years of work\n")
    before = snapshot(out)
    result = cli(*build(world, out, "--overwrite"))
    assert result.exit_code == EXIT_OUTPUT_EXISTS, result.output
    error_line(result, "thesis.txt", "did not write")
    assert snapshot(out) == before
    assert not leftovers(tmp_path)


def test_run_refuses_a_foreign_file_in_a_stage_output_before_the_first_stage(world, tmp_path, cli):
    """`run --overwrite` into a workspace whose renders/ holds a foreign file: refused (exit 4) before any stage
    computes anything (all outputs are checked before the first stage, like the options)."""
    ws = tmp_path / "ws"
    shutil.copytree(_model(world), ws / "sparse" / "0")
    (ws / "renders").mkdir()
    (ws / "renders" / "thesis.txt").write_text("four years of work\n")
    before = snapshot(ws)
    result = cli(*_run_args(world, ws, "--overwrite"))
    assert result.exit_code == EXIT_OUTPUT_EXISTS, result.output
    error_line(result, "thesis.txt")
    assert snapshot(ws) == before, "a stage wrote into the workspace before the refusal"
    assert not leftovers(tmp_path)


WRONG_KIND = {
    # case: (args builder, make the output: "dir" where a file is written, "file" where a folder is)
    "splat -o existing-dir.ply": (_splat_args, "x.ply", "dir"),
    "eval -o existing-dir.json": (_eval_args, "m.json", "dir"),
    "convert --to transforms -o existing-dir.json": (
        lambda w, out, *e: _convert_args(w, out, "--to", "transforms", *e), "t.json", "dir"),
    "convert --to llff -o existing-dir.npy": (
        lambda w, out, *e: _convert_args(w, out, "--to", "llff", *e), "p.npy", "dir"),
    "render -o a-file": (_render_args, "some_file", "file"),
    "refine -o a-file": (_refine_args, "some_file", "file"),
    "poses -o a-file": (_poses_args, "some_file", "file"),
    "run -o a-file": (_run_args, "some_file", "file"),
    "convert -o a-file": (_convert_args, "some_file", "file"),
    "finetune -o a-file": (_finetune_args, "some_file", "file"),
    "splat -o below-a-file": (_splat_args, "some_file/x.ply", "parent-file"),
    "eval -o below-a-file": (_eval_args, "some_file/m.json", "parent-file"),
}


@pytest.mark.parametrize("case", list(WRONG_KIND))
def test_an_output_of_the_wrong_kind_is_a_usage_error_and_stays(world, tmp_path, cli, case):
    """A folder where a file is written, or a file where a folder is: exit 2, with or without --overwrite."""
    build, name, kind = WRONG_KIND[case]
    out = tmp_path / name
    if kind == "dir":
        out.mkdir()
        (out / "keep.txt").write_text("mine\n")
    elif kind == "file":
        out.write_text("a file, not a folder\n")
    else:
        out.parent.write_text("a file, not a folder\n")
    holder = out if kind != "parent-file" else out.parent
    before = snapshot(holder)
    result = cli(*build(world, out, "--overwrite"))
    assert result.exit_code == EXIT_USAGE, result.output
    error_line(result, str(holder))
    assert snapshot(holder) == before and (holder.is_dir() == (kind == "dir"))
    assert not leftovers(tmp_path)


EXISTING = {
    # command: (args builder, output, make it as a previous run of the command would have)
    "splat": (_splat_args, "x.ply", lambda w, out: shutil.copy(w.ply, out)),
    "eval": (_eval_args, "m.json", lambda w, out: out.write_text("{}\n")),
    "render": (_render_args, "renders", None),
    "refine": (_refine_args, "refined", None),
    "poses": (_poses_args, "ws", lambda w, out: shutil.copytree(_model(w), out / "sparse" / "0")),
    "convert": (_convert_args, "ws", lambda w, out: shutil.copytree(_model(w), out / "sparse" / "0")),
}


@pytest.mark.parametrize("command", list(EXISTING))
def test_an_existing_output_without_overwrite_is_exit_4_and_stays(world, tmp_path, cli, command):
    build, name, make = EXISTING[command]
    out = tmp_path / name
    if make is None:  # a previous run of the same command
        assert cli(*build(world, out), record=False).exit_code == EXIT_OK
    else:
        make(world, out)
    before = snapshot(out)
    result = cli(*build(world, out))
    assert result.exit_code == EXIT_OUTPUT_EXISTS, result.output
    error_line(result, "--overwrite")
    assert snapshot(out) == before and not leftovers(tmp_path)


def _write_twice(cli, build, world, out) -> None:
    """The command into ``out``, then again with --overwrite: both succeed."""
    first = cli(*build(world, out), record=False)
    assert first.exit_code == EXIT_OK, first.output
    again = cli(*build(world, out, "--overwrite"))
    assert again.exit_code == EXIT_OK, again.output


def test_rerendering_into_its_own_output_with_overwrite_works(world, tmp_path, cli):
    out = tmp_path / "renders"
    _write_twice(cli, _render_args, world, out)
    assert sorted(p.name for p in out.iterdir()) == [".2xplat-manifest.json"] + [f"000{i}.png" for i in range(6)]
    assert not leftovers(tmp_path)


def test_rerefining_into_its_own_output_with_overwrite_works(world, tmp_path, cli):
    out = tmp_path / "refined"
    _write_twice(cli, _refine_args, world, out)
    assert (out / "sparse" / "0").is_dir() and (out / "renders" / "0001.png").is_file()
    assert not leftovers(tmp_path)


def _inside_input(case, w, tmp):
    """(args, the input that must survive) for an output that is, or contains, one of the command's inputs."""
    if case == "run -o the-image-folder":
        scene = copy_scene(w, tmp / "s")
        return _run_args(w, scene / "images", "--overwrite", images=scene / "images"), scene
    if case == "render -o the-folder-holding-its-ply-and-model":
        scene = copy_scene(w, tmp / "s")
        shutil.copy(w.ply, scene / "scene.ply")
        return ["render", scene / "scene.ply", "--poses", scene / "sparse" / "0", "-o", scene, "--overwrite",
                "--backend", "cpu", "-q"], scene
    if case == "refine -o the-folder-holding-its-ply":
        scene = copy_scene(w, tmp / "s")
        shutil.copy(w.ply, scene / "scene.ply")
        return ["refine", scene / "scene.ply", "--poses", scene / "sparse" / "0", "--images", scene / "images",
                "-o", scene, "--overwrite", "--targets", "0001.png", "--iters", "1", "--size", "0", "-q"], scene
    if case == "eval -o one-of-its-ground-truth-images":
        scene = copy_scene(w, tmp / "s")
        return ["eval", "--renders", w.scene / "images", "--images", scene / "images", "--no-lpips", "-o",
                scene / "images" / "0000.png", "--overwrite", "-q"], scene
    if case == "convert -o the-workspace-it-reads":
        scene = copy_scene(w, tmp / "s")
        return ["convert", scene, "-o", scene, "--overwrite", "-q"], scene
    if case == "poses -o the-workspace-whose-sparse-0-is-the-image-folder":
        ws = tmp / "ws"
        shutil.copytree(w.scene / "images", ws / "sparse" / "0")
        return _poses_args(w, ws, "--overwrite", images=ws / "sparse" / "0"), ws
    if case == "finetune -o its-data-folder":
        scene = copy_scene(w, tmp / "s")
        return _finetune_args(w, scene, "--overwrite", data=scene), scene
    raise AssertionError(case)


@pytest.mark.parametrize("case", [
    "run -o the-image-folder", "render -o the-folder-holding-its-ply-and-model", "refine -o the-folder-holding-its-ply",
    "eval -o one-of-its-ground-truth-images", "convert -o the-workspace-it-reads",
    "poses -o the-workspace-whose-sparse-0-is-the-image-folder", "finetune -o its-data-folder",
])  # fmt: skip
def test_an_output_that_is_or_contains_an_input_is_refused_before_work(world, tmp_path, cli, case):
    args, keep = _inside_input(case, world, tmp_path)
    before = snapshot(keep)
    result = cli(*args)
    assert result.exit_code == EXIT_USAGE, result.output
    error_line(result)
    assert snapshot(keep) == before
    assert not leftovers(tmp_path)


# ====================================================================== §3 no silent wrong result from bad inputs
def test_quaternions_scaled_by_2_are_normalized_with_a_warning_and_render_correctly(world, tmp_path, cli):
    scene = copy_scene(world, tmp_path / "s")
    edit_model(scene / "sparse" / "0", scale_quaternions(2.0))
    good = cli(*_render_args(world, tmp_path / "good"), record=False)
    assert good.exit_code == EXIT_OK, good.output
    args = _render_args(world, tmp_path / "scaled")
    args[3] = scene / "sparse" / "0"
    result = cli(*args)
    assert result.exit_code == EXIT_OK, result.output
    (warning,) = warning_lines(result)
    assert "normalised the rotation quaternions of 6 of 6 images" in warning and "norm 2" in warning
    for i in range(6):
        diff = np.abs(read_png(tmp_path / "good" / f"000{i}.png") - read_png(tmp_path / "scaled" / f"000{i}.png"))
        assert diff.max() <= 1, (i, diff.max())


def test_quaternions_scaled_by_2_give_zero_pose_error_in_eval(world, tmp_path, cli):
    scene = copy_scene(world, tmp_path / "s")
    edit_model(scene / "sparse" / "0", scale_quaternions(2.0))
    result = cli("eval", "--poses", scene / "sparse" / "0", "--reference", _model(world), "-o", tmp_path / "m.json",
                 "-q")
    assert result.exit_code == EXIT_OK, result.output
    assert len(warning_lines(result)) == 1
    poses = json.loads((tmp_path / "m.json").read_text())["poses"]
    errors = [v for row in poses["per_view"] for k, v in row.items() if k.startswith("v1_err") and v is not None]
    assert errors and max(errors) < 1e-3, errors


ZERO_QUAT = {
    "render": lambda w, m, out: ["render", w.ply, "--poses", m, "-o", out, "--backend", "cpu", "-q"],
    "splat": lambda w, m, out: ["splat", w.scene / "images", "--poses", m, "-o", out / "x.ply", *SPLAT_FAST, "-q"],
    "refine": lambda w, m, out: ["refine", w.ply, "--poses", m, "--images", w.scene / "images", "-o", out,
                                 "--targets", "0001.png", "--iters", "1", "--size", "0", "-q"],
    "eval --poses": lambda w, m, out: ["eval", "--poses", m, "--reference", _model(w), "-o", out / "m.json", "-q"],
    "run (provided sparse/0)": None,
}


@pytest.mark.parametrize("command", list(ZERO_QUAT))
def test_a_zero_quaternion_is_bad_input_naming_the_image(world, tmp_path, cli, command):
    if command.startswith("run"):
        ws = tmp_path / "ws"
        shutil.copytree(_model(world), ws / "sparse" / "0")
        edit_model(ws / "sparse" / "0", scale_quaternions(0.0, ("0002.png",)))
        before = snapshot(ws)
        result = cli(*_run_args(world, ws))
        assert result.exit_code == EXIT_BAD_INPUT, result.output
        error_line(result, "'0002.png'", "zero rotation quaternion")
        assert snapshot(ws) == before
        return
    model = copy_scene(world, tmp_path / "s") / "sparse" / "0"
    edit_model(model, scale_quaternions(0.0, ("0002.png",)))
    out = tmp_path / "out"
    result = cli(*ZERO_QUAT[command](world, model, out))
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    error_line(result, str(model), "'0002.png'", "zero rotation quaternion")
    assert not out.exists() or not any(out.iterdir())
    assert not leftovers(tmp_path)


@pytest.mark.parametrize("command", ["splat", "render", "refine"])
@pytest.mark.parametrize("fx", ["0", "-50", "nan", "inf"])
def test_bad_focal_length_is_bad_input_naming_the_camera(world, tmp_path, cli, command, fx):
    model = copy_scene(world, tmp_path / "s") / "sparse" / "0"
    edit_model(model, set_focal(float(fx)))
    out = tmp_path / "out"
    build = ZERO_QUAT[command]
    result = cli(*build(world, model, out))
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    line = error_line(result, "cameras.txt", "camera 1")
    assert ("non-finite" in line) if fx in ("nan", "inf") else ("focal length" in line and "positive" in line)
    assert not out.exists() or not any(out.iterdir())
    assert not leftovers(tmp_path)


@pytest.mark.parametrize("bad", ["nan-means", "inf-scales", "zero-quaternions", "nan-colour"])
def test_unusable_ply_rows_are_dropped_with_a_counted_warning_and_the_render_is_right(world, tmp_path, cli, bad):
    cols = gaussian_columns(world.gaussians)
    clean = write_raw_ply(tmp_path / "clean.ply", cols)
    extra = {k: np.resize(v[:3], 3).copy() for k, v in cols.items()}
    key = {"nan-means": ("x", np.nan), "inf-scales": ("scale_1", np.inf), "nan-colour": ("f_dc_2", np.nan)}.get(bad)
    if key:
        extra[key[0]][:] = key[1]
    else:
        for i in range(4):
            extra[f"rot_{i}"][:] = 0.0
    dirty = write_raw_ply(tmp_path / "dirty.ply", {k: np.concatenate([cols[k], extra[k]]) for k in cols})
    args = _render_args(world, tmp_path / "clean")
    args[1] = clean
    assert cli(*args, record=False).exit_code == EXIT_OK
    args = _render_args(world, tmp_path / "dirty")
    args[1] = dirty
    result = cli(*args)
    assert result.exit_code == EXIT_OK, result.output
    (warning,) = warning_lines(result)
    n = len(world.gaussians) + 3
    assert f"{dirty}: dropped 3 of {n} Gaussians" in warning, warning
    for i in range(6):  # not blank, not white: the same image as without the bad rows
        name = f"000{i}.png"
        assert np.array_equal(read_png(tmp_path / "clean" / name), read_png(tmp_path / "dirty" / name)), name


@pytest.mark.parametrize("command", ["render", "refine"])
@pytest.mark.parametrize("bad", ["all-nan", "all-zero-quaternions", "zero-vertices"])
def test_a_ply_without_a_usable_gaussian_is_bad_input(world, tmp_path, cli, command, bad):
    cols = gaussian_columns(world.gaussians)
    if bad == "zero-vertices":
        cols = {k: v[:0] for k, v in cols.items()}
    elif bad == "all-nan":
        cols = {k: np.full_like(v, np.nan) for k, v in cols.items()}
    else:
        cols = {k: (np.zeros_like(v) if k.startswith("rot_") else v) for k, v in cols.items()}
    ply = write_raw_ply(tmp_path / "bad.ply", cols)
    out = tmp_path / "out"
    args = (_render_args if command == "render" else _refine_args)(world, out)
    args[1] = ply
    result = cli(*args)
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    error_line(result, str(ply), "no Gaussians" if bad == "zero-vertices" else "no usable Gaussian")
    assert not out.exists()
    assert not leftovers(tmp_path)


def test_prune_opacity_2_is_refused_and_nothing_written(world, tmp_path, cli):
    out = tmp_path / "x.ply"
    result = cli(*_splat_args(world, out, "--prune-opacity", "2"))
    assert result.exit_code == EXIT_USAGE, result.output
    error_line(result, "--prune-opacity")
    assert not out.exists() and not leftovers(tmp_path)


def _spaced_images(world, folder: Path) -> Path:
    folder.mkdir(parents=True)
    for i, src in enumerate(sorted((world.scene / "images").iterdir())):
        shutil.copy(src, folder / f"my photo {i}.png")
    return folder


def test_poses_text_refuses_image_names_with_spaces(world, tmp_path, cli):
    images = _spaced_images(world, tmp_path / "images")
    ws = tmp_path / "ws"
    result = cli(*_poses_args(world, ws, "--text", images=images))
    assert result.exit_code == EXIT_USAGE, result.output
    error_line(result, "'my photo 0.png'", "whitespace")
    assert not ws.exists() and not leftovers(tmp_path)


def test_convert_text_refuses_image_names_with_spaces(world, tmp_path, cli):
    model = read_model(_model(world))
    src = write_model(replace(model.cameras, names=[f"my photo {i}.png" for i in range(6)]), tmp_path / "bin" / "sparse"
                      / "0")
    out = tmp_path / "ws"
    result = cli("convert", src, "-o", out, "--text", "-q")
    assert result.exit_code == EXIT_USAGE, result.output
    error_line(result, "'my photo 0.png'", "whitespace")
    assert not out.exists() and not leftovers(tmp_path)


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


TRUNCATED = {
    "poses": lambda w, s, out: _poses_args(w, out / "ws", images=s / "images"),
    "splat": lambda w, s, out: ["splat", s / "images", "--poses", s / "sparse" / "0", "-o", out / "x.ply", *SPLAT_FAST,
                                "-q"],
    "eval": lambda w, s, out: ["eval", "--renders", w.jpeg / "images", "--images", s / "images", "--no-lpips", "-o",
                               out / "m.json", "-q"],
    "refine": lambda w, s, out: ["refine", w.ply, "--poses", s / "sparse" / "0", "--images", s / "images", "-o",
                                 out / "ref", "--targets", "0003.jpg", "--iters", "1", "--size", "0", "-q"],
    "run": lambda w, s, out: _run_args(w, out / "ws", images=s / "images"),
}


@pytest.mark.parametrize("command", list(TRUNCATED))
def test_a_truncated_jpeg_is_bad_input_for_every_stage(world, tmp_path, cli, command):
    """One image check everywhere: the header is fine, the pixels end half-way."""
    scene = copy_scene(world, tmp_path / "s", "jpeg")
    _truncate(scene / "images" / "0003.jpg")
    before = snapshot(scene)
    out = tmp_path / "out"
    out.mkdir()
    result = cli(*TRUNCATED[command](world, scene, out))
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    error_line(result, "0003.jpg")
    assert not any(out.iterdir()), list(out.rglob("*"))
    assert snapshot(scene) == before and not leftovers(tmp_path)


# ============================================================ §4 every bad option is exit 2 before any work starts
#: Inputs that do not exist: an option checked at parse time fails with exit 2 before anything looks for them
#: (a check that runs later reports the missing input, exit 3, instead).
def _nowhere_args(command: str, out: Path) -> list:
    nowhere = out.parent / "nowhere"
    return {
        "splat": ["splat", nowhere / "images", "--poses", nowhere / "sparse", "-o", out / "x.ply", "--expert",
                  "classical"],
        "poses": ["poses", nowhere / "images", "-o", out, "--expert", "sfm"],
        "run": ["run", nowhere / "images", "-o", out, "--geometry", "sfm", "--appearance", "classical"],
        "eval": ["eval", "--renders", nowhere / "r", "--images", nowhere / "i", "-o", out / "m.json"],
        "refine": ["refine", nowhere / "s.ply", "--poses", nowhere / "m", "--images", nowhere / "i", "-o", out],
        "render": ["render", nowhere / "s.ply", "--poses", nowhere / "m", "-o", out],
        "finetune": ["finetune", nowhere / "data", "-o", out],
        "convert": ["convert", nowhere / "model", "-o", out, "--to", "llff"],
    }[command]


NUMERIC = [
    ("splat", "--resolution", "0"), ("splat", "--resolution", "1"), ("splat", "--iterations", "-1"),
    ("splat", "--budget-s", "0"), ("splat", "--budget-s", "-1"), ("splat", "--budget-s", "nan"),
    ("splat", "--views", "0"), ("splat", "--views", "1"),
    ("splat", "--prune-opacity", "-0.1"), ("splat", "--prune-opacity", "1"), ("splat", "--prune-opacity", "2"),
    ("splat", "--max-gaussians", "0"), ("splat", "--mvs-scale", "0"), ("splat", "--mvs-scale", "1.5"),
    ("poses", "--resolution", "0"), ("poses", "--resolution", "1"), ("poses", "--max-views", "1"),
    ("poses", "--max-views", "0"), ("poses", "--threads", "0"),
    ("run", "--resolution", "0"), ("run", "--resolution", "1"), ("run", "--iterations", "-1"),
    ("run", "--budget-s", "0"), ("run", "--budget-s", "-1"), ("run", "--holdout", "-2"), ("run", "--holdout", "1"),
    ("eval", "--resolution", "0"), ("eval", "--resolution", "1"), ("eval", "--epa-iters", "0"),
    ("eval", "--max-scenes", "0"),
    ("refine", "--size", "1"), ("refine", "--size", "-1"), ("refine", "--iters", "0"), ("refine", "--iters", "-1"),
    ("refine", "--lr", "0"), ("refine", "--lr", "-1"), ("refine", "--budget-s", "0"), ("refine", "--pose-lr", "0"),
    ("refine", "--lpips-weight", "-1"), ("refine", "--background", "5,5,5"), ("refine", "--background", "1,1"),
    ("render", "--background", "5,5,5"), ("render", "--background", "1,1"), ("render", "--background", "nan,0,0"),
    ("render", "--background", "-0.5,0,0"),
    ("finetune", "--resolution", "0"), ("finetune", "--steps", "0"), ("finetune", "--lr", "0"),
    ("finetune", "--beta1", "1"), ("finetune", "--beta2", "1"), ("finetune", "--ema-decay", "1"),
    ("finetune", "--reverse-prob", "2"), ("finetune", "--warmup", "-1"), ("finetune", "--save-every", "0"),
    ("finetune", "--dpt-chunk", "0"), ("finetune", "--perceptual-weight", "-1"), ("finetune", "--grad-clip", "-1"),
    ("convert", "--bounds", "0,1"), ("convert", "--bounds", "2,1"),
    # huge or non-finite values, which used to reach pycolmap as an "internal error" or a file holding inf
    ("poses", "--resolution", "1000000000000"), ("poses", "--threads", "1000000000000"),
    ("poses", "--intrinsics", "inf,100,80,60"), ("splat", "--resolution", "100000"),
    ("eval", "--resolution", "100000"), ("convert", "--bounds", "1,inf"),
    ("refine", "--lpips-weight", "inf"), ("finetune", "--grad-clip", "inf"), ("finetune", "--weight-decay", "inf"),
    ("finetune", "--opacity-weight", "nan"), ("refine", "--size", "100000000"),
]  # fmt: skip


@pytest.mark.parametrize("command,option,value", NUMERIC, ids=[" ".join(c) for c in NUMERIC])
def test_every_numeric_option_out_of_range_is_exit_2_at_parse_time(tmp_path, cli, command, option, value):
    out = tmp_path / "out"
    result = cli(*_nowhere_args(command, out), f"{option}={value}", "-q")
    assert result.exit_code == EXIT_USAGE, result.output
    error_line(result, option)
    assert not out.exists() and not leftovers(tmp_path)


def _help_row(command: str, option: str) -> str:
    result = runner.invoke(app, [command, "-h"], env={"COLUMNS": "250"}, terminal_width=250)
    assert result.exit_code == 0
    rows, current = [], None
    for line in result.output.splitlines():
        cell = line.strip("│ ").strip()
        if cell.startswith("-"):
            current = [cell]
            rows.append(current)
        elif current is not None and cell:
            current.append(cell)
    for row in rows:
        if row[0].split()[0] == option:
            return " ".join(row)
    raise AssertionError(f"{option} not in `2xplat {command} -h`")


RANGED = sorted({(c, o) for c, o, _ in NUMERIC if o not in ("--background", "--bounds", "--intrinsics")})


@pytest.mark.parametrize("command,option", RANGED, ids=[" ".join(c) for c in RANGED])
def test_help_states_the_allowed_range(command, option):
    """Issue 9 §4: the allowed range is in --help (typer's ``[x>=16]`` or words like ``(> 0)``, ``in (0, 1]``)."""
    row = _help_row(command, option)
    assert any(s in row for s in ("x>=", "x<=", "<=x", "<x", "> 0", ">= ", "<= ", " < ", "N >= 2", "(0, 1]",
                                  "[0, 1)", "at least")), row


def test_run_holdout_that_leaves_fewer_than_2_views_is_refused_before_any_stage(world, tmp_path, cli):
    images = tmp_path / "images"
    images.mkdir()
    for name in ("0000.png", "0001.png", "0002.png"):
        shutil.copy(world.scene / "images" / name, images / name)
    ws = tmp_path / "ws"
    result = cli(*_run_args(world, ws, "--holdout", "2", images=images))
    assert result.exit_code == EXIT_USAGE, result.output
    error_line(result, "--holdout 2", "fewer than 2")
    assert not ws.exists(), list(ws.rglob("*"))
    assert not leftovers(tmp_path)


def test_finetune_on_missing_data_names_the_data_not_the_weights(tmp_path, cli):
    data = tmp_path / "no_such_dataset"
    result = cli("finetune", data, "-o", tmp_path / "ft", "-q")
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    line = error_line(result, str(data))
    assert "VGG" not in line and "weights" not in line
    assert not (tmp_path / "ft").exists()


@pytest.mark.parametrize("command", ["render", "refine"])
def test_backend_gsplat_without_cuda_is_exit_7_with_the_reason(world, tmp_path, cli, command):
    out = tmp_path / "out"
    args = (_render_args if command == "render" else _refine_args)(world, out)
    args[args.index("--backend") + 1] = "gsplat"
    result = cli(*args)
    assert result.exit_code == EXIT_NOT_AVAILABLE, result.output
    error_line(result, "--backend gsplat", "CUDA")
    assert not out.exists() and not leftovers(tmp_path)


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA machine may have a working gsplat")
def test_backend_gsplat_on_this_cpu_machine_without_device_is_exit_7(world, tmp_path, cli):
    out = tmp_path / "out"
    result = cli("render", world.ply, "--poses", _model(world), "-o", out, "--backend", "gsplat", "-q")
    assert result.exit_code == EXIT_NOT_AVAILABLE, result.output
    error_line(result, "--backend gsplat")
    assert not out.exists()


def test_backend_auto_falls_back_to_the_cpu(world, tmp_path, cli):
    out = tmp_path / "out"
    result = cli("render", world.ply, "--poses", _model(world), "-o", out, "--backend", "auto", "-q")
    assert result.exit_code == EXIT_OK, result.output
    assert len(list(out.glob("*.png"))) == 6


def test_an_unknown_backend_is_a_usage_error(world, tmp_path, cli):
    out = tmp_path / "out"
    args = _render_args(world, out)
    args[args.index("--backend") + 1] = "vulkan"
    result = cli(*args)
    assert result.exit_code == EXIT_USAGE, result.output
    error_line(result, "--backend")
    assert not out.exists()


@pytest.mark.parametrize("command", COMMANDS)
def test_overwrite_takes_no_value(tmp_path, cli, command):
    out = tmp_path / "out"
    result = cli(*_nowhere_args(command, out), "--overwrite", "false", "-q")
    assert result.exit_code == EXIT_USAGE, result.output
    error_line(result, "false")
    assert not out.exists()


@pytest.mark.parametrize("command", COMMANDS)
def test_help_shows_flags_without_bool(command):
    result = runner.invoke(app, [command, "-h"], env={"COLUMNS": "250"}, terminal_width=250)
    assert result.exit_code == 0
    assert "<bool>" not in result.output and "BOOLEAN" not in result.output
    assert "--overwrite" in result.output


# -------------------------------------------------------------------------------------- read-only locations
@pytest.fixture(scope="module")
def readonly_root(tmp_path_factory):
    """``(folder, how)``: a read-only tmpfs mounted on ``folder`` (``how="mount"``) where permitted, else a plain
    folder whose writes the ``readonly`` fixture makes fail with EROFS (``how="simulated"``)."""
    folder = tmp_path_factory.mktemp("readonly")
    mounted = False
    may_mount = hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("mount")
    if os.environ.get("TWOXPLAT_TEST_READONLY") != "simulated" and may_mount:
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(folder)],
                                 capture_output=True).returncode == 0
    read_only = False
    if mounted:
        try:
            (folder / "probe").write_text("x")
        except OSError as exc:
            read_only = exc.errno == errno.EROFS
        else:
            (folder / "probe").unlink()
        if not read_only:
            subprocess.run(["umount", str(folder)], check=False)
            mounted = False
    try:
        yield folder, "mount" if read_only else "simulated"
    finally:
        if mounted:
            subprocess.run(["umount", str(folder)], check=False)


@pytest.fixture
def readonly(readonly_root, monkeypatch):
    folder, how = readonly_root
    if how == "simulated":
        def refuse(original):
            def call(*args, dir=None, **kwargs):
                if dir is not None and Path(os.path.realpath(dir)).is_relative_to(os.path.realpath(folder)):
                    raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(dir))
                return original(*args, dir=dir, **kwargs)

            return call

        monkeypatch.setattr(tempfile, "mkstemp", refuse(tempfile.mkstemp))
        monkeypatch.setattr(tempfile, "mkdtemp", refuse(tempfile.mkdtemp))
    return folder, how


WORK = ("twoxplat.experts.appearance.classical.run.run", "twoxplat.experts.appearance.mvp.run.run",
        "twoxplat.render.rasterization", "twoxplat.render.scene.rasterization", "twoxplat.experts.geometry.sfm.run.run", "twoxplat.experts.geometry.da3.run.run",
        "twoxplat.pipeline.refine.run_epa",
        "twoxplat.pipeline.evaluate.evaluate_images", "twoxplat.pipeline.convert._read",
        "twoxplat.training.data.find_scenes", "twoxplat.pipeline.run._Stages.__call__")

READONLY = {
    "splat": lambda w, ro: _splat_args(w, ro / "x.ply"),
    "render": lambda w, ro: _render_args(w, ro / "renders"),
    "refine": lambda w, ro: _refine_args(w, ro / "refined"),
    "poses": lambda w, ro: _poses_args(w, ro / "ws"),
    "run": lambda w, ro: _run_args(w, ro / "ws"),
    "eval": lambda w, ro: _eval_args(w, ro / "m.json"),
    "convert": lambda w, ro: _convert_args(w, ro / "ws"),
    "finetune": lambda w, ro: _finetune_args(w, ro / "ft"),
}


@pytest.mark.parametrize("command", list(READONLY))
def test_a_read_only_output_location_is_exit_3_before_work(world, readonly, cli, command, monkeypatch):
    folder, how = readonly

    def no_work(*_a, **_k):
        raise AssertionError("work started before the output location was checked")

    for target in WORK:  # where each stage's work starts; the refusal must come first
        monkeypatch.setattr(target, no_work)
    result = cli(*READONLY[command](world, folder), note=f"({how} read-only)")
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    line = error_line(result, str(folder))
    assert "read-only" in line or "cannot write" in line, line
    assert not any(folder.iterdir())


# ============================================================================= §5 interrupted runs leave no litter
def _stale_case(command: str, w: World, out_root: Path) -> tuple[list, Path, bool]:
    """(args of a successful write, its output, whether the output is a folder)."""
    if command == "splat":
        return _splat_args(w, out_root / "scene.ply"), out_root / "scene.ply", False
    if command == "eval":
        return _eval_args(w, out_root / "metrics.json"), out_root / "metrics.json", False
    if command == "render":
        return _render_args(w, out_root / "renders"), out_root / "renders", True
    if command == "refine":
        return _refine_args(w, out_root / "refined"), out_root / "refined", True
    if command == "convert":
        return _convert_args(w, out_root / "ws"), out_root / "ws" / "sparse" / "0", True
    if command == "convert --to transforms":
        return (_convert_args(w, out_root / "transforms.json", "--to", "transforms"), out_root / "transforms.json",
                False)
    raise AssertionError(command)


@pytest.mark.parametrize("command", ["splat", "eval", "render", "refine", "convert", "convert --to transforms"])
def test_stale_temporaries_of_dead_runs_are_removed_by_the_next_write(world, tmp_path, cli, command):
    args, output, is_dir = _stale_case(command, world, tmp_path / "out")
    output.parent.mkdir(parents=True, exist_ok=True)
    suffix = "" if is_dir else output.suffix
    dead = output.parent / f"{TMP_PREFIX}{output.name}.{dead_pid()}.k3j9x2{suffix}"
    live = output.parent / f"{TMP_PREFIX}{output.name}.{os.getppid()}.a8b7c6{suffix}"
    other = output.parent / f"{TMP_PREFIX}other.ply.{dead_pid()}.zzzzzz.ply"  # not this output's: left alone
    for tmp in (dead, live):
        if is_dir:
            tmp.mkdir()
            (tmp / "half-written.png").write_bytes(b"\x89PNG half")
        else:
            tmp.write_bytes(b"ply\nformat binary_little_endian 1.0\n" + b"\0" * 4096)
    other.write_bytes(b"ply\n")
    result = cli(*args)
    assert result.exit_code == EXIT_OK, result.output
    assert output.is_dir() if is_dir else output.is_file()
    assert not dead.exists(), "the dead run's temporary was not removed"
    assert live.exists(), "a running process's temporary was removed"
    assert other.exists()
    assert sorted(leftovers(tmp_path)) == sorted([live, other])


_KILLED_SPLAT = textwrap.dedent("""
    import sys, time
    import twoxplat.io.ply

    def write_half_then_hang(path, *args):
        with open(path, "wb") as f:
            f.write(b"ply\\nformat binary_little_endian 1.0\\n" + b"\\0" * 65536)
        print("WRITING", flush=True)
        time.sleep(600)

    twoxplat.io.ply._write_float_vertices = write_half_then_hang
    from twoxplat.cli.main import app
    sys.argv = ["2xplat", *sys.argv[1:]]
    app()
""")


def test_a_splat_killed_while_writing_leaves_a_temporary_that_the_next_run_removes(world, tmp_path, cli):
    """A real `2xplat splat` killed with SIGKILL in the middle of writing its .ply (the write is made to hang
    half-way so that the kill lands there every time)."""
    out = tmp_path / "out" / "scene.ply"
    out.parent.mkdir()
    args = [str(a) for a in _splat_args(world, out)]
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_SPLAT, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    watchdog = threading.Timer(240, proc.kill)
    watchdog.start()
    try:
        line = proc.stdout.readline()
        assert line.strip() == "WRITING", (line, proc.stderr.read() if proc.poll() is not None else "")
        temporaries = list(out.parent.glob(f"{TMP_PREFIX}scene.ply.{proc.pid}.*.ply"))
        assert len(temporaries) == 1, list(out.parent.iterdir())
        proc.kill()  # SIGKILL: no cleanup runs
        proc.wait()
    finally:
        watchdog.cancel()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -9
    assert not out.exists() and temporaries[0].exists()
    result = cli(*args)
    assert result.exit_code == EXIT_OK, result.output
    assert out.is_file() and not leftovers(tmp_path)


# ============================================================================================ the table printer
def _print_table(path: Path) -> None:
    import re

    rows = [json.loads(line) for line in path.read_text().splitlines()]
    print("| # | case | command | exit | message (first 100 characters; temporary folders shown as .../) |")
    print("|---|---|---|---|---|")
    for i, r in enumerate(rows, 1):
        msg = re.sub(r"\S*/pytest-\d+/(test_[^/\s]+/)?", ".../", r["message"]).replace("|", "\\|")
        msg = msg[:100] + ("..." if len(msg) > 100 else "")
        print(f"| {i} | {r['case']} | {r['command']} | {r['exit']} | {msg} |")


if __name__ == "__main__":  # python tests/test_hostile_inputs.py: run the module and print the table
    with tempfile.TemporaryDirectory() as tmp:
        table = Path(tmp) / "table.jsonl"
        table.touch()
        code = subprocess.call([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__],
                               env={**os.environ, TABLE_ENV: str(table)})
        _print_table(table)
    sys.exit(code)
