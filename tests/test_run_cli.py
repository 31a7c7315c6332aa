"""`2xplat run`: the whole chain into one workspace, stage skipping, and held-out scores."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.io.images import load_image
from twoxplat.metrics.image import psnr
from twoxplat.pipeline import poses, render, splat
from twoxplat.synthetic import make_example

runner = CliRunner()


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    out = tmp_path_factory.mktemp("example") / "scene"
    make_example(out, num_views=16)
    return out


def _mean_color_psnr(example, held_out: list[str]) -> float:
    names = sorted(p.name for p in (example / "images").iterdir())
    images = {n: load_image(example / "images" / n) for n in names}
    mean = np.mean([images[n] for n in names if n not in held_out], axis=(0, 1, 2))
    gts = torch.stack([torch.from_numpy(images[n]).permute(2, 0, 1) for n in held_out])
    return float(psnr(torch.from_numpy(mean).float()[None, :, None, None].expand_as(gts), gts).mean())


def test_run_with_ground_truth_poses_scores_held_out_views_and_skips_done_stages(example, tmp_path):
    ws = tmp_path / "ws"
    # Any stage's output can be provided by hand: here the ground-truth model replaces the poses stage.
    shutil.copytree(example / "sparse", ws / "sparse")
    args = ["run", str(example / "images"), "-o", str(ws), "--holdout", "8", "--budget-s", "600", "--iterations", "60", "--quiet"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    for path in ("scene.ply", "renders/0001.png", "heldout/0000.png", "heldout/0008.png", "metrics.json", "run.json"):
        assert (ws / path).exists(), path
    summary = json.loads((ws / "run.json").read_text())
    assert summary["held_out"] == ["0000.png", "0008.png"] and summary["context_views"] == 14
    assert [s["status"] for s in summary["stages"]] == ["provided", "computed", "computed", "computed"]
    # Held-out views are never seen by the splat; a splat that generalises to new viewpoints must beat the best
    # constant prediction, the context views' mean colour, clearly (measured: 14.1 dB against 12.4 dB at 60 steps).
    assert summary["metrics"]["psnr"] > _mean_color_psnr(example, summary["held_out"]) + 1.5, summary["metrics"]

    again = runner.invoke(app, args)
    assert again.exit_code == 0
    summary = json.loads((ws / "run.json").read_text())
    assert [s["status"] for s in summary["stages"]] == ["provided", "reused", "reused", "reused"]


def test_run_never_scores_views_it_trained_on(example, tmp_path):
    """Issue 9 §2: a .ply trained with another --holdout is not reused to score views it has seen."""
    ws = tmp_path / "ws"
    shutil.copytree(example / "sparse", ws / "sparse")
    base = ["run", str(example / "images"), "-o", str(ws), "--iterations", "5"]
    first = runner.invoke(app, base + ["--holdout", "8"])
    assert first.exit_code == 0, first.output
    assert "no counterpart" not in first.output  # the training views are not "missing" renders
    ply = (ws / "scene.ply").read_bytes()

    refused = runner.invoke(app, base + ["--holdout", "4", "-q"])
    assert refused.exit_code == 4, refused.output
    assert "scene.ply" in refused.output and "changed: images, options" in refused.output
    assert (ws / "scene.ply").read_bytes() == ply  # nothing replaced

    redone = runner.invoke(app, base + ["--holdout", "4", "--overwrite", "-q"])
    assert redone.exit_code == 0, redone.output
    summary = json.loads((ws / "run.json").read_text())
    assert summary["held_out"] == ["0000.png", "0004.png", "0008.png", "0012.png"] and summary["context_views"] == 12
    assert [s["status"] for s in summary["stages"]] == ["provided", "computed", "computed", "computed"]
    splat_row = summary["stages"][1]
    used = {p.rsplit("/", 1)[-1] for p, _, _ in splat_row["inputs"]["images"]}
    assert used.isdisjoint(summary["held_out"]) and len(used) == 12


def test_run_refuses_an_empty_folder(tmp_path):
    (tmp_path / "images").mkdir()
    result = runner.invoke(app, ["run", str(tmp_path / "images"), "-o", str(tmp_path / "ws")])
    assert result.exit_code == 3 and not (tmp_path / "ws").exists()


def test_run_refuses_an_unknown_precision_before_the_first_stage(example, tmp_path):
    result = runner.invoke(app, ["run", str(example / "images"), "-o", str(tmp_path / "ws"), "--geometry", "sfm",
                                 "--precision", "fp16"])
    assert result.exit_code == 2, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("2xplat: error:")]
    assert len(errors) == 1 and "--precision fp16: expected one of auto, fp32, bf16" in errors[0]
    assert not (tmp_path / "ws").exists()


def test_run_hands_its_precision_to_both_learned_stages(example, tmp_path):
    from twoxplat.pipeline import run

    _, poses_config, splat_config = run._check(example / "images", tmp_path / "ws", run.RunConfig(
        geometry="sfm", appearance="classical", precision="bf16"))
    assert poses_config.precision == splat_config.precision == "bf16"
    assert not (tmp_path / "ws").exists()  # checked, nothing written


def test_run_says_when_held_out_views_cannot_be_scored(example, tmp_path):
    """A held-out view without a camera (it did not register) is not silently dropped from the score."""
    from twoxplat.io.colmap import read_cameras, write_model

    cams = read_cameras(example / "sparse" / "0")
    write_model(cams.select_names([n for n in cams.names if n != "0000.png"]), tmp_path / "ws" / "sparse" / "0")
    result = runner.invoke(app, ["run", str(example / "images"), "-o", str(tmp_path / "ws"), "--holdout", "8",
                                 "--iterations", "2"])
    assert result.exit_code == 0, result.output
    assert "1 of 2 held-out views did not register and are not scored (0000.png)" in result.output
    assert json.loads((tmp_path / "ws" / "run.json").read_text())["held_out"] == ["0008.png"]


# ---------------------------------------------------------------------------------- the record and its reuse
#: Small and fast: the classical expert for two steps on 32-pixel working images.
FAST = ["--appearance", "classical", "--iterations", "2", "--resolution", "32", "--device", "cpu"]


def _run(images, ws, *extra, quiet: bool = True):
    return runner.invoke(app, ["run", str(images), "-o", str(ws), *FAST, *(["-q"] if quiet else []), *extra])


def _with_model(example, ws):
    """A workspace whose poses are the ground-truth model, put there by hand ("provided")."""
    shutil.copytree(example / "sparse", ws / "sparse")
    return ws


def _stages(ws) -> list[tuple[str, str]]:
    return [(s["stage"], s["status"]) for s in json.loads((ws / "run.json").read_text())["stages"]]


def _error(result) -> str:
    errors = [line for line in result.output.splitlines() if line.startswith("2xplat: error:")]
    assert len(errors) == 1, result.output
    return errors[0]


def _interrupted(*args, **kwargs):
    raise KeyboardInterrupt


def _bump_mtime(path):
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))


@pytest.mark.parametrize("when", ["in-the-splat", "just-after-poses-wrote-the-model"])
def test_an_interrupted_run_keeps_the_record_of_the_poses_it_computed(example, tmp_path, monkeypatch, when):
    """Without a record the model run computed itself counted as "provided" and was reused for other images."""
    images = tmp_path / "images"
    shutil.copytree(example / "images", images)
    ws = tmp_path / "ws"
    real_poses = poses.main

    def poses_then_interrupted(*args, **kwargs):
        real_poses(*args, **kwargs)
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        if when == "in-the-splat":
            m.setattr(splat, "main", _interrupted)
        else:
            m.setattr(poses, "main", poses_then_interrupted)
        first = _run(images, ws, "--geometry", "sfm")
    assert first.exit_code == 130, first.output
    if when == "in-the-splat":
        assert _stages(ws) == [("poses", "computed"), ("undistort", "computed")]  # SfM's SIMPLE_RADIAL camera
        _bump_mtime(images / "0003.png")
        changed = _run(images, ws, "--geometry", "sfm")
        assert changed.exit_code == 4, changed.output
        assert str(ws / "sparse" / "0") in _error(changed) and "changed: images" in _error(changed)
    else:  # the model is complete, but whether its record would have matched is unknown
        assert _stages(ws) == [("poses", "unfinished")]
        again = _run(images, ws, "--geometry", "sfm")
        assert again.exit_code == 4, again.output
        assert str(ws / "sparse" / "0") in _error(again) and "an earlier run failed after writing it" in _error(again)


def test_a_splat_survives_a_failure_of_a_later_stage(example, tmp_path, monkeypatch):
    ws = _with_model(example, tmp_path / "ws")
    with monkeypatch.context() as m:
        m.setattr(render, "main", _interrupted)
        first = _run(example / "images", ws)
    assert first.exit_code == 130, first.output
    again = _run(example / "images", ws)
    assert again.exit_code == 0, again.output
    assert _stages(ws) == [("poses", "provided"), ("splat", "reused"), ("render", "computed")]


def test_the_same_paths_spelled_another_way_are_the_same_inputs(example, tmp_path, monkeypatch):
    ws = _with_model(example, tmp_path / "ws")
    assert _run(example / "images", ws).exit_code == 0
    monkeypatch.chdir(tmp_path)
    again = _run(os.path.relpath(example / "images", tmp_path), "ws")
    assert again.exit_code == 0, again.output
    assert _stages(ws) == [("poses", "provided"), ("splat", "reused"), ("render", "reused")]


@pytest.mark.parametrize("keep_times", [True, False], ids=["cp -a", "cp -r"])
def test_a_copied_workspace_matches_its_own_outputs_and_still_sees_changed_images(example, tmp_path, keep_times):
    images = tmp_path / "images"
    shutil.copytree(example / "images", images)
    ws, copy = tmp_path / "ws", tmp_path / "copy"
    assert _run(images, ws, "--geometry", "sfm").exit_code == 0
    # `cp -a` keeps modification times, `cp -r` does not: the workspace's own files are known by their content
    shutil.copytree(ws, copy, symlinks=True, copy_function=shutil.copy2 if keep_times else shutil.copyfile)
    again = _run(images, copy, "--geometry", "sfm")
    assert again.exit_code == 0, again.output
    assert _stages(copy) == [("poses", "reused"), ("undistort", "reused"), ("splat", "reused"), ("render", "reused")]
    _bump_mtime(images / "0003.png")  # the copy's model is run's own, not "provided": its images are compared
    changed = _run(images, copy, "--geometry", "sfm")
    assert changed.exit_code == 4 and "changed: images" in _error(changed)


def test_a_missing_upstream_output_is_refused_before_any_work(example, tmp_path):
    ws = _with_model(example, tmp_path / "ws")
    assert _run(example / "images", ws).exit_code == 0
    (ws / "scene.ply").unlink()
    refused = _run(example / "images", ws)
    assert refused.exit_code == 4, refused.output
    error = _error(refused)
    assert str(ws / "scene.ply") in error and str(ws / "renders") in error and "--overwrite" in error
    assert not (ws / "scene.ply").exists()  # the splat was not recomputed only to be refused at render
    redone = _run(example / "images", ws, "--overwrite")
    assert redone.exit_code == 0, redone.output
    # the same seed gives the same .ply bytes, so the renders made from the deleted one still match it
    assert _stages(ws) == [("poses", "provided"), ("splat", "computed"), ("render", "reused")]


@pytest.mark.parametrize("folder", ["renders", "heldout"])
def test_run_refuses_an_image_folder_inside_a_stage_output(example, tmp_path, folder):
    """`run WS/renders -o WS --overwrite` replaced the very folder it read; heldout/ is not written without
    --holdout, but an earlier run's scores there are removed."""
    ws = _with_model(example, tmp_path / "ws")
    assert _run(example / "images", ws, "--holdout", "8").exit_code == 0
    before = {p: p.read_bytes() for p in (ws / folder).iterdir()}
    result = _run(ws / folder, ws, "--overwrite")
    assert result.exit_code == 2, result.output
    assert _error(result).startswith(f"2xplat: error: {ws / folder}:")
    assert {p: p.read_bytes() for p in (ws / folder).iterdir()} == before


def test_run_looks_for_cuda_before_the_first_stage(example, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    result = _run(example / "images", tmp_path / "ws", "--geometry", "sfm", "--device", "cuda")
    assert result.exit_code == 2, result.output
    assert "--device cuda: no CUDA device" in _error(result)
    assert not (tmp_path / "ws").exists()  # SfM did not run first


def test_a_run_without_held_out_views_removes_only_the_scores_an_earlier_run_made(example, tmp_path):
    ws = _with_model(example, tmp_path / "ws")
    assert _run(example / "images", ws, "--holdout", "8").exit_code == 0
    (ws / "heldout" / "notes.txt").write_text("mine\n")
    result = _run(example / "images", ws, "--holdout", "0", "--overwrite", quiet=False)
    assert result.exit_code == 0, result.output
    assert not (ws / "metrics.json").exists()
    assert sorted(p.name for p in (ws / "heldout").iterdir()) == ["notes.txt"]
    removed = [line for line in result.output.splitlines() if "eval: removed" in line]
    assert len(removed) == 1 and "kept 1 file(s)" in removed[0], result.output
    record = json.loads((ws / "run.json").read_text())
    assert "eval" not in [s["stage"] for s in record["stages"] + record.get("earlier", [])]
    # scores run.json does not record as run's own are left alone
    (ws / "metrics.json").write_text("{}\n")
    again = _run(example / "images", ws, "--holdout", "0")
    assert again.exit_code == 0, again.output
    assert (ws / "metrics.json").read_text() == "{}\n"


@pytest.mark.parametrize("corrupt", ["inputs-a-list", "result-a-string", "status-a-number"])
def test_a_malformed_record_counts_as_none(example, tmp_path, corrupt):
    ws = _with_model(example, tmp_path / "ws")
    assert _run(example / "images", ws).exit_code == 0
    record = json.loads((ws / "run.json").read_text())
    key, value = {"inputs-a-list": ("inputs", [1]), "result-a-string": ("result", "x"),
                  "status-a-number": ("status", 5)}[corrupt]
    for stage in record["stages"]:
        stage[key] = value
    (ws / "run.json").write_text(json.dumps(record))
    result = _run(example / "images", ws)
    assert result.exit_code == 4, result.output
    assert str(ws / "scene.ply") in _error(result) and "no record of how it was made" in _error(result)


@pytest.mark.parametrize("args, code, message", [
    (["--geometry", "x"], 2, "--geometry x: expected one of auto, da3, sfm"),
    (["--appearance", "x"], 2, "--appearance x: expected one of"),
    (["--geometry", "da3"], 5, ("pass --geometry-checkpoint PATH|HUB_ID or set $TWOXPLAT_DA3_CHECKPOINT "
                                "(or use --geometry sfm)")),
])
def test_errors_of_the_stage_checks_name_runs_options(example, tmp_path, monkeypatch, args, code, message):
    monkeypatch.delenv("TWOXPLAT_DA3_CHECKPOINT", raising=False)
    result = _run(example / "images", tmp_path / "ws", *args)
    assert result.exit_code == code, result.output
    assert message in _error(result) and "--expert" not in _error(result)
    assert not (tmp_path / "ws").exists()


def test_refine_without_holdout_is_a_usage_error(example, tmp_path):
    result = _run(example / "images", tmp_path / "ws", "--refine")
    assert result.exit_code == 2, result.output
    assert "--refine" in _error(result) and "--holdout" in _error(result)
    assert not (tmp_path / "ws").exists()


def test_a_provided_model_is_recorded_by_its_own_files_only(example, tmp_path):
    ws = _with_model(example, tmp_path / "ws")
    assert _run(example / "images", ws).exit_code == 0
    row = json.loads((ws / "run.json").read_text())["stages"][0]
    assert row["stage"] == "poses" and row["status"] == "provided" and "inputs" not in row
    files = sorted(p.name for p in (ws / "sparse" / "0").iterdir())
    assert [path for path, _, _ in row["result"]] == [f"sparse/0/{name}" for name in files]


def test_run_refine_refuses_a_foreign_file_in_refined_before_the_first_stage(example, tmp_path):
    ws = tmp_path / "ws"
    (ws / "refined" / "renders").mkdir(parents=True)
    (ws / "refined" / "renders" / "thesis.txt").write_text("mine")
    result = runner.invoke(app, ["run", str(example / "images"), "-o", str(ws), "--holdout", "8", "--refine",
                                 "--iterations", "2", "-q"])
    assert result.exit_code == 4 and "renders/thesis.txt" in result.output, result.output
    assert sorted(p.name for p in ws.iterdir()) == ["refined"]  # nothing computed
    assert (ws / "refined" / "renders" / "thesis.txt").read_text() == "mine"


def test_run_refuses_a_junk_checkpoint_before_the_first_stage(example, tmp_path):
    import torch
    from safetensors.torch import save_file

    from twoxplat.experts.checkpoints import probe_file

    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    result = runner.invoke(app, ["run", str(example / "images"), "-o", str(tmp_path / "ws"),
                                 "--appearance-checkpoint", str(junk)])
    assert result.exit_code == 3 and f"{junk}: not a PyTorch checkpoint" in result.output, result.output
    assert not (tmp_path / "ws").exists()
    # real files pass the probe: a torch.save archive, a safetensors file
    torch.save({"w": torch.zeros(2)}, tmp_path / "ok.pt")
    save_file({"w": torch.zeros(2)}, str(tmp_path / "ok.safetensors"))
    probe_file(tmp_path / "ok.pt")
    probe_file(tmp_path / "ok.safetensors")
    (tmp_path / "bad.safetensors").write_bytes(b"\x10" + b"\0" * 7 + b"{not json}xxxxxx")
    with pytest.raises(Exception, match="not a readable .safetensors file"):
        probe_file(tmp_path / "bad.safetensors")
