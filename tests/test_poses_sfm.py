"""``2xplat poses --expert sfm`` on real scenes recovers the ground-truth cameras (scored with ``2xplat eval``).

Thresholds come from measurements (seeds 0-2, CPU, pycolmap 4.2.1: ``2xplat poses IMAGES -o WS --max-views N
--seed S``, then ``2xplat eval --poses WS --reference GT``). V1 is the YoNoSplat AUC (for one scene,
AUC@5 = 1 - e/10 for a mean view error e < 5°), V2 the VGGT pair AUC. Measured: fern 8 views V1 AUC@5
0.902-0.903 (e = 0.97-0.98°), V2 0.893-0.900; fox 10 views V1 0.934-0.938 (e = 0.62-0.66°), V2 0.982-0.987.
The thresholds (V1 >= 0.80, i.e. e <= 2°; V2 >= 0.75) leave a 2x margin on the error, while the same models
read with a wrong convention (c2w taken as w2c, or OpenGL axes) score 0.00-0.01.
"""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.io.colmap import read_model
from twoxplat.io.images import list_images
from twoxplat.pipeline.poses import select_views

runner = CliRunner()
CASES = {  # case: (scene, views, extra options, stored image size (W, H), relative focal-length tolerance)
    # Forward-facing fern couples focal length and depth: 8 views gave +5.9..6.5% (3 seeds); fox 10 views +0.8..0.9%.
    "fern": ("fern", 8, ["--text"], (504, 378), 0.10),
    "fox": ("fox", 10, [], (288, 512), 0.03),
    # GLOMAP with the GT intrinsics as the focal prior, 12 views: V1 AUC@5 0.973, V2 0.997 (6 views collapse).
    "fox-global": ("fox", 12, ["--mapper", "global", "--intrinsics", "GT"], (288, 512), 1e-12),
}
MIN_AUC5_V1 = 0.80
MIN_AUC5_V2 = 0.75


@pytest.fixture(scope="module", params=sorted(CASES))
def run(request, data_dir, tmp_path_factory):
    scene, views, extra, size, focal_tol = CASES[request.param]
    images = data_dir / scene / "images"
    if "GT" in extra:
        K = read_model(data_dir / scene / "sparse" / "0").cameras.K[0].tolist()
        extra = [",".join(map(repr, (K[0][0], K[1][1], K[0][2], K[1][2]))) if a == "GT" else a for a in extra]
    workspace = tmp_path_factory.mktemp(request.param) / "ws"
    args = ["poses", str(images), "-o", str(workspace), "--max-views", str(views), "--seed", "0", "--json", *extra]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout[result.stdout.index("{"):])
    metrics_path = workspace / "metrics.json"
    ev = runner.invoke(app, ["eval", "--poses", str(workspace), "--reference", str(data_dir / scene / "sparse" / "0"),
                             "-o", str(metrics_path), "--quiet"])
    assert ev.exit_code == 0, ev.output
    expected_names = select_views(list_images(images), views)
    return {
        "scene": scene, "workspace": workspace, "summary": summary, "names": expected_names, "size": size,
        "text": "--text" in extra, "focal_tol": focal_tol, "global": "global" in extra,
        # COLMAP's default camera model, or a fixed PINHOLE camera for known intrinsics
        "camera_model": "PINHOLE" if "--intrinsics" in extra else "SIMPLE_RADIAL",
        "metrics": json.loads(metrics_path.read_text())["poses"],
        "reference": data_dir / scene / "sparse" / "0",
    }


def test_every_image_registers_with_subpixel_error(run):
    s = run["summary"]
    assert s["expert"] == "sfm"
    assert s["registered"] == s["images"] == len(run["names"]) and s["unregistered"] == []
    assert 0 < s["mean_reprojection_error_px"] < 1.0
    assert s["points3D"] > 100


def test_model_layout_names_cameras_and_frame(run):
    model_dir = run["workspace"] / "sparse" / "0"
    ext = ".txt" if run["text"] else ".bin"
    assert {p.name for p in model_dir.iterdir()} >= {f"cameras{ext}", f"images{ext}", f"points3D{ext}"}
    rec = pycolmap.Reconstruction(str(model_dir))
    assert {c.model_name for c in rec.cameras.values()} == {run["camera_model"]}
    assert {(c.width, c.height) for c in rec.cameras.values()} == {tuple(run["size"])}
    # a model with distortion comes with the PINHOLE workspace undistorted from it, as image_undistorter writes it
    undistorted = run["workspace"] / "undistorted"
    assert undistorted.exists() == (run["camera_model"] != "PINHOLE")
    model = read_model(undistorted / "sparse" / "0" if undistorted.exists() else model_dir)
    cams = model.cameras
    assert cams.names == run["names"]  # exactly the folder's names, in order
    assert set(model.camera_ids) == {1}  # one shared camera by default
    assert all((undistorted / "images" / n).is_file() for n in cams.names) or not undistorted.exists()
    np.testing.assert_allclose(cams.w2c[0].numpy(), np.eye(4), atol=1e-9)  # world = first image
    assert float((cams.centers - cams.centers[0]).norm(dim=-1).max()) == pytest.approx(1.0, abs=1e-9)
    # Real multi-view tracks, so that COLMAP's bundle adjuster can refine the model.
    assert min(p.track.length() for p in rec.points3D.values()) >= 2


def test_focal_length_matches_the_ground_truth(run):
    est = next(iter(pycolmap.Reconstruction(str(run["workspace"] / "sparse" / "0")).cameras.values()))
    gt = read_model(run["reference"]).cameras.K[0]
    assert est.model_name == run["camera_model"]
    assert est.params[0] == pytest.approx(float(gt[0, 0]), rel=run["focal_tol"])


def test_poses_match_the_ground_truth(run):
    m = run["metrics"]
    assert m["count"] == len(run["names"])
    assert m["auc_v1_yonosplat"]["auc@5"] >= MIN_AUC5_V1, m["auc_v1_yonosplat"]
    assert m["auc_v2_vggt"]["auc@5"] >= MIN_AUC5_V2, m["auc_v2_vggt"]
    assert m["relative_rotation_error_deg"]["max"] < 2.0


def test_sidecar_records_expert_seed_frame_and_counts(run):
    record = json.loads((run["workspace"] / "2xplat.json").read_text())["poses"]
    assert record["expert"] == "sfm" and record["seed"] == 0
    assert record["frame"].startswith("w2c OpenCV") and run["names"][0] in record["frame"]
    assert record["registered"] == len(run["names"])
    assert record["backend"]["matcher"] == "exhaustive"
    assert record["backend"]["mapper"] == ("global" if run["global"] else "incremental")
    assert record["options"]["max_views"] == len(run["names"])
    assert {"extract", "match", "map", "write", "total"} <= set(record["timings"])


def test_existing_model_is_kept_without_overwrite(run, data_dir):
    model_dir = run["workspace"] / "sparse" / "0"
    before = {p.name: p.read_bytes() for p in model_dir.iterdir()}
    result = runner.invoke(app, ["poses", str(data_dir / run["scene"] / "images"), "-o", str(run["workspace"]), "-q"])
    assert result.exit_code == 4
    assert {p.name: p.read_bytes() for p in model_dir.iterdir()} == before
