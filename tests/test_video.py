"""Video input: the sharpest frame of every window becomes WS/images/frame_NNNNNN.jpg, and ``poses`` runs on a video
as on a folder of photos (sequential matching)."""

from __future__ import annotations

import json

import cv2
import pytest
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.errors import BadInputError, OutputExistsError, UsageError
from twoxplat.io import video

runner = CliRunner()
WINDOW = 3  # 9 fps video, 3 frames kept per second


@pytest.fixture(scope="module")
def fox_video(data_dir, tmp_path_factory):
    """24 fox frames at 9 fps, each repeated three times in a row; in every window of three only the middle copy is
    sharp (the others blurred on purpose). Returns the path and the index of each sharp frame."""
    frames = sorted((data_dir / "fox" / "images").glob("*.jpg"))[:24:3]
    path = tmp_path_factory.mktemp("video") / "fox.mp4"
    first = cv2.imread(str(frames[0]))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 9.0, (first.shape[1], first.shape[0]))
    sharp = []
    for i, f in enumerate(frames):
        image = cv2.imread(str(f))
        blurred = cv2.GaussianBlur(image, (0, 0), 4.0)
        for k, frame in enumerate((blurred, image, blurred)):
            if k == 1:
                sharp.append(3 * i + k)
            writer.write(frame)
    writer.release()
    return path, sharp


def test_the_sharp_frame_of_every_window_is_kept(fox_video, tmp_path):
    path, sharp = fox_video
    out = tmp_path / "frames"
    result = video.extract_frames(path, out, fps=3.0)
    assert result["window"] == WINDOW and result["video_frames"] == 3 * len(sharp)
    assert result["frames"] == [f"frame_{i:06d}.jpg" for i in sharp]  # never a blurred copy
    assert sorted(p.name for p in out.glob("*.jpg")) == result["frames"]
    again = video.extract_frames(path, tmp_path / "again", fps=3.0)
    assert again["frames"] == result["frames"]
    assert all((out / n).read_bytes() == (tmp_path / "again" / n).read_bytes() for n in result["frames"])


def test_max_frames_widens_the_window(fox_video, tmp_path):
    path, sharp = fox_video
    result = video.extract_frames(path, tmp_path / "few", fps=3.0, max_frames=4)
    assert len(result["frames"]) == 4 and result["window"] == 6


@pytest.mark.parametrize("fps,max_frames", [(0.0, 300), (-1.0, 300), (float("nan"), 300), (3.0, 1)])
def test_bad_options_are_refused_before_any_work(fox_video, tmp_path, fps, max_frames):
    with pytest.raises(UsageError):
        video.extract_frames(fox_video[0], tmp_path / "x", fps=fps, max_frames=max_frames)
    assert not (tmp_path / "x").exists()


def test_not_a_video_and_foreign_folders(fox_video, tmp_path):
    fake = tmp_path / "clip.mp4"
    fake.write_bytes(b"not a video")
    with pytest.raises(BadInputError, match="clip.mp4: cannot decode"):
        video.extract_frames(fake, tmp_path / "out")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "holiday.jpg").write_bytes(b"x")
    with pytest.raises(OutputExistsError, match="holiday.jpg"):
        video.extract_frames(fox_video[0], tmp_path / "mine", overwrite=True)
    assert (tmp_path / "mine" / "holiday.jpg").exists()


def test_poses_on_a_video(fox_video, tmp_path):
    path, sharp = fox_video
    ws = tmp_path / "ws"
    result = runner.invoke(app, ["poses", str(path), "-o", str(ws), "--fps", "3", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output[result.output.index("{"):])
    assert summary["video"]["window"] == WINDOW and summary["images"] == len(sharp)
    assert summary["registered"] >= len(sharp) - 1
    record = json.loads((ws / "2xplat.json").read_text())["poses"]
    assert record["options"]["matcher"] == "sequential" and record["video"]["file"] == str(path)
    assert sorted(p.name for p in (ws / "images").glob("*.jpg")) == [f"frame_{i:06d}.jpg" for i in sharp]
    again = runner.invoke(app, ["poses", str(path), "-o", str(ws)])
    assert again.exit_code == 4 and "--overwrite" in again.output
    assert runner.invoke(app, ["poses", str(path), "-o", str(ws), "--overwrite"]).exit_code == 0


def test_run_on_a_video_extracts_the_frames_then_runs_the_chain(fox_video, tmp_path):
    path, sharp = fox_video
    ws = tmp_path / "ws"
    result = runner.invoke(app, ["run", str(path), "-o", str(ws), "--iterations", "2", "--holdout", "4"])
    assert result.exit_code == 0, result.output
    summary = json.loads((ws / "run.json").read_text())
    stages = [(r["stage"], r["status"]) for r in summary["stages"]]
    assert stages[:2] == [("frames", "computed"), ("poses", "computed")] and summary["video"] == str(path)
    assert sorted(p.name for p in (ws / "images").iterdir() if p.suffix == ".jpg") == [f"frame_{i:06d}.jpg" for i in sharp]
    assert json.loads((ws / "2xplat.json").read_text())["poses"]["options"]["matcher"] == "sequential"
    assert (ws / "scene.ply").is_file() and json.loads((ws / "metrics.json").read_text())["images"]["per_image"]
    again = runner.invoke(app, ["run", str(path), "-o", str(ws), "--iterations", "2", "--holdout", "4"])
    assert again.exit_code == 0, again.output
    assert all(r["status"] == "reused" for r in json.loads((ws / "run.json").read_text())["stages"])
    other = runner.invoke(app, ["run", str(path), "-o", str(ws), "--iterations", "2", "--holdout", "4", "--fps", "1"])
    assert other.exit_code == 4 and "changed: fps" in other.output  # new frames only with --overwrite


def test_the_cap_keeps_as_many_frames_as_it_allows():
    """Windows are fractional: 402 frames under a cap of 400 give 400 windows (whole windows of 2 gave 201), and
    30 fps asked at 7 fps keeps 7 per second, not 30 / round(30 / 7) = 7.5."""
    assert video.window_length(30.0, 402, 30.0, 400) == pytest.approx(402 / 400)
    assert len({int(i // video.window_length(30.0, 402, 30.0, 400)) for i in range(402)}) == 400
    assert video.window_length(30.0, 1000, 7.0, 300) == pytest.approx(30 / 7)
    assert video.window_length(9.0, 0, 3.0, 2) == 3.0  # frame count unknown: the rate alone
