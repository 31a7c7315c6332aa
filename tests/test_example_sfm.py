"""The default synthetic example is reconstructable: classical SfM registers every view, held-out ones included.

``2xplat run EXAMPLE/images --holdout 8`` needs SfM poses for all views (the held-out views 0, 8, 16 are rendered
and scored), so this runs the real poses stage on the example exactly as ``examples/make_scene.py`` writes it.
"""

from __future__ import annotations

from twoxplat import synthetic
from twoxplat.experts.geometry.sfm import reconstruct as sfm
from twoxplat.pipeline import evaluate, poses


def test_sfm_registers_every_view_of_the_default_example(tmp_path):
    example = synthetic.make_example(tmp_path / "example")  # the defaults: 24 views, seed 0
    assert len(example.cameras) == 24
    summary = poses.main(tmp_path / "example" / "images", tmp_path / "ws",
                         poses.PosesConfig(expert="sfm", overwrite=True))
    assert summary["images"] == summary["registered"] == 24

    metrics = evaluate.evaluate_poses(tmp_path / "ws" / "sparse" / "0", tmp_path / "example" / "sparse" / "0")
    # Measured for seeds 0-2: AUC@5 0.97-0.98 (v1) and 0.99-1.0 (v2), median relative rotation error 0.1-0.2°.
    assert metrics["auc_v1_yonosplat"]["auc@5"] > 0.9, metrics["auc_v1_yonosplat"]
    assert metrics["auc_v2_vggt"]["auc@5"] > 0.95, metrics["auc_v2_vggt"]
    assert metrics["relative_rotation_error_deg"]["max"] < 2.0


def test_sfm_reports_one_line_per_step_when_piped_and_batching_leaves_the_model_unchanged(tmp_path, capsys,
                                                                                        monkeypatch):
    """Issue 9 §7: features (over images), matching and mapping (registered images) each report progress; not on a
    terminal that is one closing line per step, never one per image. Extraction runs in batches for that, which
    must not change the model."""
    synthetic.make_example(tmp_path / "example", num_views=8)
    models = []
    for update_s in (0.0, 1e9):  # every image in its own pycolmap call / all after the first in one
        monkeypatch.setattr(sfm, "EXTRACTION_UPDATE_S", update_s)
        summary = poses.main(tmp_path / "example" / "images", tmp_path / f"ws{update_s:g}",
                             poses.PosesConfig(expert="sfm"))
        assert summary["registered"] == 8
        models.append(tmp_path / f"ws{update_s:g}" / "sparse" / "0")
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (models[0] / f).read_bytes() == (models[1] / f).read_bytes(), f

    lines = capsys.readouterr().err.splitlines()
    for step in ("sfm: SIFT features: 8/8 images in ", "sfm: exhaustive matching: ",
                 "sfm: incremental mapping: 8/8 registered images in "):
        assert sum(step in line for line in lines) == 2, (step, lines)  # once per run
    matching = next(line for line in lines if "exhaustive matching" in line)
    assert int(matching.split("matching: ")[1].split()[0]) > 8  # verified pairs of 8 overlapping views
    assert sum(line.startswith("[2xplat] sfm: ") for line in lines) == 2 * 4, lines  # + the opening line
