"""``2xplat finetune -o RUN``: what it may replace (issue 9 §1). A run folder holds only finetune's own files
(checkpoints/ckpt_*.pt, log.jsonl, log.csv, run.json); anything else is refused with exit 4, an existing run is
continued (--resume) or replaced (--overwrite) only when asked, and replaced only once every input is checked."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.errors import EXIT_BAD_INPUT, EXIT_MISSING_WEIGHTS, EXIT_OK, EXIT_OUTPUT_EXISTS, EXIT_USAGE
from twoxplat.io.atomic import MANIFEST, TMP_PREFIX
from twoxplat.synthetic import make_example

runner = CliRunner()
#: A seeded tiny model for one step on 32-pixel crops, without the perceptual loss (no VGG weights needed).
TINY = ["--from-scratch", "--geometry-preset", "da3-tiny-l", "--appearance-preset", "tiny", "--resolution", "32",
        "--views", "2", "--targets", "2", "--batch", "1", "--window", "2-5", "--perceptual-weight", "0",
        "--steps", "1", "--device", "cpu", "-q"]
CKPT_1 = "checkpoints/ckpt_0000000000000001.pt"


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("finetune_data")
    make_example(root / "scene", num_views=6, size=48)
    return root


def finetune(data, out, *extra):
    return runner.invoke(app, ["finetune", str(data), "-o", str(out), *TINY, *map(str, extra)])


def snapshot(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def previous_run(out: Path) -> dict[str, str]:
    """The files a 100-step finetune run leaves (contents are placeholders: only their names matter here)."""
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "ckpt_0000000000000100.pt").write_bytes(b"weights of the previous run")
    (out / "log.jsonl").write_text('{"step": 100, "loss": 0.5}\n')
    (out / "log.csv").write_text("step,loss\n100,0.5\n")
    (out / "run.json").write_text('{"steps": 100}\n')
    return snapshot(out)


def steps_logged(out: Path) -> list[int]:
    return [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()]


def _not_vgg_weights(tmp_path):
    save_file({"classifier.0.weight": torch.zeros(2, 2)}, tmp_path / "vgg19.safetensors")
    return ["--perceptual-weight", "0.2", "--vgg-weights", tmp_path / "vgg19.safetensors"]


LATE_FAULTS = {
    # fault found after the output check: (extra options or a data folder, expected exit code)
    "no scenes in the data": (lambda tmp: [], EXIT_BAD_INPUT),
    "no VGG weights": (lambda tmp: ["--perceptual-weight", "0.2"], EXIT_MISSING_WEIGHTS),
    "VGG weights without VGG-19 features": (_not_vgg_weights, EXIT_BAD_INPUT),
    "missing model weights": (lambda tmp: ["--init", tmp / "nowhere.pt"], EXIT_MISSING_WEIGHTS),
    "resolution the model cannot take": (lambda tmp: ["--resolution", "36"], EXIT_USAGE),
}


@pytest.mark.parametrize("fault", list(LATE_FAULTS))
def test_overwrite_keeps_the_previous_run_when_a_later_check_fails(data, tmp_path, fault):
    """Issue 9 §1: `finetune emptydata -o ft --overwrite` emptied ft/ and then said "no scenes found"."""
    out = tmp_path / "ft"
    before = previous_run(out)
    extra, code = LATE_FAULTS[fault]
    source = tmp_path / "empty" if fault == "no scenes in the data" else data
    source.mkdir(exist_ok=True)
    result = finetune(source, out, "--overwrite", *extra(tmp_path))
    assert result.exit_code == code, result.output
    assert snapshot(out) == before


def test_overwrite_replaces_the_previous_run_and_its_leftovers(data, tmp_path):
    out = tmp_path / "ft"
    previous_run(out)
    # temporaries of writes killed midway (atomic_path's names for run.json and a checkpoint)
    (out / f"{TMP_PREFIX}run.json.999999.abcd1234.json").write_text("{")
    (out / "checkpoints" / f"{TMP_PREFIX}ckpt_0000000000000200.pt.999999.abcd1234.pt").write_bytes(b"half")
    result = finetune(data, out, "--overwrite")
    assert result.exit_code == EXIT_OK, result.output
    assert sorted(snapshot(out)) == sorted([CKPT_1, "log.csv", "log.jsonl", "run.json"])
    assert steps_logged(out) == [1]
    assert json.loads((out / "run.json").read_text())["options"]["steps"] == 1


@pytest.mark.parametrize("flag", [None, "--overwrite", "--resume"])
def test_a_folder_holding_files_finetune_does_not_write_is_refused(data, tmp_path, flag):
    """Issue 9 §1: `finetune -o <a run workspace>` wrote its checkpoints there and replaced the workspace's
    run.json. Whatever the flags, a folder holding other files is left as it is."""
    ws = tmp_path / "ws"
    (ws / "sparse" / "0").mkdir(parents=True)
    (ws / "sparse" / "0" / "cameras.bin").write_bytes(b"model")
    (ws / "scene.ply").write_bytes(b"ply")
    (ws / "run.json").write_text('{"workspace": "ws"}\n')
    before = snapshot(ws)
    result = finetune(data, ws, *([flag] if flag else []))
    assert result.exit_code == EXIT_OUTPUT_EXISTS, result.output
    assert "scene.ply" in result.output and "did not write" in result.output
    assert snapshot(ws) == before and not (ws / "checkpoints").exists()


def test_files_another_2xplat_command_wrote_are_not_finetunes_either(data, tmp_path):
    """A render folder lists its images in its manifest: 2xplat's, but not a finetune run's."""
    out = tmp_path / "renders"
    out.mkdir()
    (out / "0000.png").write_bytes(b"png")
    (out / MANIFEST).write_text(json.dumps({"files": ["0000.png"]}))
    before = snapshot(out)
    result = finetune(data, out, "--overwrite")
    assert result.exit_code == EXIT_OUTPUT_EXISTS, result.output
    assert "0000.png" in result.output and "finetune does not write" in result.output
    assert snapshot(out) == before


def test_an_existing_run_needs_resume_or_overwrite(data, tmp_path):
    """Without either flag an existing run is refused (before, run.json alone was silently replaced)."""
    out = tmp_path / "ft"
    out.mkdir()
    (out / "run.json").write_text('{"steps": 100}\n')
    before = snapshot(out)
    result = finetune(data, out)
    assert result.exit_code == EXIT_OUTPUT_EXISTS, result.output
    assert "--resume" in result.output and "--overwrite" in result.output
    assert snapshot(out) == before


def test_resume_continues_a_run_and_with_no_checkpoint_starts_afresh(data, tmp_path):
    out = tmp_path / "ft"
    assert finetune(data, out).exit_code == EXIT_OK
    resumed = finetune(data, out, "--resume", "--steps", "2")
    assert resumed.exit_code == EXIT_OK, resumed.output
    assert steps_logged(out) == [1, 2] and (out / "checkpoints" / "ckpt_0000000000000002.pt").is_file()
    # A run killed before its first checkpoint: its log rows belong to no checkpoint, so a resume drops them.
    for ckpt in (out / "checkpoints").iterdir():
        ckpt.unlink()
    again = finetune(data, out, "--resume")
    assert again.exit_code == EXIT_OK, again.output
    assert steps_logged(out) == [1] and sorted(snapshot(out)) == sorted([CKPT_1, "log.csv", "log.jsonl", "run.json"])


def test_resume_and_overwrite_together_is_a_usage_error(data, tmp_path):
    out = tmp_path / "ft"
    before = previous_run(out)
    result = finetune(data, out, "--resume", "--overwrite")
    assert result.exit_code == EXIT_USAGE and "--resume" in result.output, result.output
    assert snapshot(out) == before


def test_help_says_what_overwrite_replaces():
    text = re.sub(r"[│\s]+", " ", runner.invoke(app, ["finetune", "--help"], env={"COLUMNS": "120"}).output)
    assert "--overwrite deletes only those files, and only once every input is checked" in text
    assert "A folder holding any other file is refused (exit 4)" in text
