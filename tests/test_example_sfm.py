"""The default synthetic example is reconstructable: classical SfM registers every view, held-out ones included.

``2xplat run EXAMPLE/images --holdout 8`` needs SfM poses for all views (the held-out views 0, 8, 16 are rendered
and scored), so this runs the real poses stage on the example exactly as ``examples/make_scene.py`` writes it.
"""

from __future__ import annotations

from twoxplat import synthetic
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
