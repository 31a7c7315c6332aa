"""``2xplat poses --expert da3``: the learned backend end to end, with tiny DA3 checkpoints written to tmp folders.

Two checkpoints:

* ``full``: an upstream-layout folder (``model.safetensors`` with ``model.*`` keys + ``config.json`` naming the
  ``da3-tiny-full`` preset), random weights, DualDPT head included -> the upstream upper-bound resize, depth.
* ``programmed``: the 2Xplat ``.pt`` layout (``ema`` -> ``pose_regressor.model.*``), pruned (backbone + camera
  decoder) -> the paper's cover + centre crop to 224². Random weights, except that the camera decoder's MLP is the
  identity and its three output heads are solved by least squares so that on four rendered views of the
  synthetic scene it predicts exactly the cameras they were rendered with (relative poses at half scale, a known
  field of view mapped to the stored size as the stage maps it). That checks the whole camera path -- c2w ->
  w2c, ``invert_K`` through the crop, re-anchoring -- and gives SIFT tracks that triangulate and bundle-adjust.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import OpenImageIO as oiio
import pycolmap
import pytest
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import save_file
from typer.testing import CliRunner

from twoxplat import console
from twoxplat.cameras import Cameras, invert_se3, rotation_angle, rotmat_to_quat_xyzw
from twoxplat.cli.main import app
from twoxplat.io.layout import output_name
from twoxplat.experts.geometry.da3.model import PRESETS, DA3Net, DepthAnything3
from twoxplat.experts.geometry.da3 import run as da3_run
from twoxplat.experts.geometry.da3.load import load_da3
from twoxplat.io.images import list_images
from twoxplat.io.preprocess import load_views, plan_resize_crop, upper_bound_resize
from twoxplat.pipeline import poses
from twoxplat.synthetic import make_cameras, make_scene, render

runner = CliRunner()
NOISE_SIZE = (64, 48)  # (W, H) of the random images
SCENE_LONG_SIDE = 320  # the rendered scene: 320x240
FOV_DEG = 42.0  # programmed field of view (both axes) at the network's square input


@pytest.fixture(autouse=True)
def _no_da3_checkpoint(monkeypatch):
    monkeypatch.delenv(poses.ENV_DA3_CHECKPOINT, raising=False)
    yield
    console.set_quiet(False)  # --quiet runs set process-wide state; later tests capture the log


def _poses(*args):
    return runner.invoke(app, ["poses", *map(str, args)])


def _error_line(result) -> str:
    lines = [line for line in result.output.splitlines() if line.startswith("2xplat: error:")]
    assert len(lines) == 1, result.output
    return lines[0]


def _sidecar(workspace) -> dict:
    return json.loads((workspace / "2xplat.json").read_text())["poses"]


def _by_name(rec: pycolmap.Reconstruction) -> dict:
    return {im.name: im for im in rec.images.values()}


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def full_checkpoint(tmp_path_factory):
    folder = tmp_path_factory.mktemp("da3_full")
    torch.manual_seed(0)
    state = {"model." + k: v.clone() for k, v in DA3Net("da3-tiny-full").state_dict().items()}
    for i in (1, 2, 3):  # the shared aux LayerNorm is stored once, as upstream files do
        for p in ("weight", "bias"):
            del state[f"model.head.scratch.output_conv2_aux.{i}.2.{p}"]
    save_file(state, folder / "model.safetensors")
    (folder / "config.json").write_text(json.dumps({"model_name": "da3-tiny-full"}))
    return folder


@pytest.fixture(scope="module")
def noise_images(tmp_path_factory):
    folder = tmp_path_factory.mktemp("noise") / "images"
    (folder / "sub").mkdir(parents=True)
    rng = np.random.default_rng(0)
    w, h = NOISE_SIZE
    for name in ("000.png", "001.jpg", "002.png", "sub/003.png"):
        Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(folder / name)
    return folder


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Four neighbouring orbit views (7.5° apart) of the synthetic scene, rendered with the intrinsics the stage
    must write (a programmed field of view at the 224² network input, mapped back through the crop), and the
    cameras' poses relative to the first view."""
    cams = make_cameras(64, SCENE_LONG_SIDE).select([0, 1, 2, 3])
    W, H = int(cams.width[0]), int(cams.height[0])
    side = da3_run.DA3_TWOXPLAT_RESOLUTION
    f_net = (side / 2) / math.tan(math.radians(FOV_DEG) / 2)
    K_net = torch.tensor([[f_net, 0, side / 2], [0, f_net, side / 2], [0, 0, 1]], dtype=torch.float64)
    K = plan_resize_crop(H, W, side).invert_K(K_net)
    names = ["a.png", "b.png", "c.png", "d.png"]
    rendered = Cameras(names=names, w2c=cams.w2c, K=K.expand(4, 3, 3).clone(), width=cams.width,
                       height=cams.height)
    images, _ = render(make_scene(0), rendered, supersample=1)
    folder = tmp_path_factory.mktemp("scene") / "images"
    folder.mkdir()
    for name, image in zip(names, images):
        Image.fromarray(image.numpy()).save(folder / name)
    return {"images": folder, "names": names, "relative": invert_se3(cams.c2w[0]) @ cams.c2w, "K": K,
            "size": (W, H)}


@pytest.fixture(scope="module")
def programmed_checkpoint(tmp_path_factory, scene):
    """A random pruned tiny network whose camera heads are solved (least squares, exact for four views) so that
    on the scene's images it predicts the scene's cameras: c2w relative to view 0 at half scale, FOV_DEG."""
    torch.manual_seed(1)
    geometry = DepthAnything3("da3-tiny-l", prune=True, ref_view_strategy="middle").eval()
    dec = geometry.model.cam_dec
    rel = scene["relative"]
    fov = torch.full((len(rel), 2), math.radians(FOV_DEG), dtype=torch.float64)
    targets = torch.cat([0.5 * rel[:, :3, 3], rotmat_to_quat_xyzw(rel[:, :3, :3]), fov], dim=-1)  # [4, 9]
    with torch.no_grad():
        for linear in dec.backbone[::2]:  # identity MLP: the heads see ReLU(camera token)
            linear.weight.copy_(torch.eye(linear.weight.shape[0]))
            linear.bias.zero_()
        views = load_views(scene["images"], scene["names"], da3_run.DA3_TWOXPLAT_RESOLUTION)
        tokens = geometry(views.images[None])["features"].cam_tokens[-1][0]
        weights = torch.linalg.lstsq(dec.backbone(tokens).double(), targets, driver="gelsd").solution.T
        for head, rows in ((dec.fc_t, slice(0, 3)), (dec.fc_qvec, slice(3, 7)), (dec.fc_fov[0], slice(7, 9))):
            head.weight.copy_(weights[rows])
            head.bias.zero_()
        achieved = geometry(views.images[None])["pose_encoding"][0]
    assert torch.allclose(achieved.double(), targets, atol=1e-5)
    ema = {"pose_regressor." + k: v.clone() for k, v in geometry.state_dict().items()}
    path = tmp_path_factory.mktemp("da3_2xplat") / "2xplat.pt"
    torch.save({"ema": ema, "model": ema, "param_update_step": torch.tensor(7)}, path)
    return path


# ------------------------------------------------------------------------------------ upstream preprocessing
@pytest.mark.parametrize("size, long_side, expected", [
    ((1200, 1600), 504, (378, 504)),  # REFERENCE.md §3.3
    ((480, 640), 640, (476, 644)),  # no first resize; 640 -> 644, 480 -> 476 (nearest multiples of 14)
    ((512, 288), 504, (504, 280)),  # portrait: 283.5 -> 284 -> 280
    ((48, 64), 56, (42, 56)),
])
def test_upper_bound_resize_keeps_the_aspect_and_maps_k_back(size, long_side, expected):
    H, W = size
    image = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    K = torch.tensor([[0.9 * W, 0, W / 2], [0, 0.9 * W, H / 2], [0, 0, 1]], dtype=torch.float64)
    chw, K_net, plan = upper_bound_resize(image, K, long_side)
    assert tuple(chw.shape) == (3, *expected) and chw.dtype == torch.float32 and 0 <= chw.min() <= chw.max() <= 1
    assert (plan.top, plan.left) == (0, 0) and (plan.out_height, plan.out_width) == expected
    assert (K_net[0, 2], K_net[1, 2]) == (expected[1] / 2, expected[0] / 2)  # the centre stays the centre
    torch.testing.assert_close(plan.invert_K(K_net), K, rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------------- random full network
def test_full_checkpoint_end_to_end(full_checkpoint, noise_images, tmp_path):
    workspace = tmp_path / "ws"
    result = _poses(noise_images, "-o", workspace, "--expert", "da3", "--checkpoint", full_checkpoint,
                    "--resolution", 56, "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout[result.stdout.index("{"):])
    names = list_images(noise_images)
    assert summary["expert"] == "da3" and summary["registered"] == 4 and summary["points3D"] == 0
    assert "estimated peak memory" in result.output
    # Progress over the one forward pass: its transformer blocks and the head; piped, one closing line.
    layers = PRESETS["da3-tiny-full"].depth + 1
    forward = [line for line in result.output.splitlines() if "da3: forward pass" in line]
    assert len(forward) == 1 and f"da3: forward pass on cpu, fp32: {layers}/{layers} layers in" in forward[0]

    rec = pycolmap.Reconstruction(str(workspace / "sparse" / "0"))
    images = _by_name(rec)
    assert sorted(images) == names and "sub/003.png" in images
    assert len(rec.cameras) == 4  # auto: one predicted camera per image
    w, h = NOISE_SIZE
    for cam in rec.cameras.values():
        assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (w, h)
        fx, fy, cx, cy = cam.params
        assert fx > 0 and fy > 0 and (cx, cy) == pytest.approx((w / 2, h / 2), abs=1e-9)  # no crop upstream
    np.testing.assert_allclose(images[names[0]].cam_from_world().matrix(), np.eye(4)[:3], atol=1e-9)
    centers = np.stack([images[n].projection_center() for n in names])
    assert np.linalg.norm(centers, axis=-1).max() == pytest.approx(1.0, abs=1e-9)

    backend = _sidecar(workspace)["backend"]
    assert backend["preset"] == "da3-tiny-full" and backend["checkpoint_kind"] == "upstream DA3 file"
    assert backend["network_size"] == [56, 42] and backend["precision"] == "fp32"
    assert backend["network_reference_strategy"] == "saddle_balanced"
    assert backend["memory"]["estimate_bytes"] > backend["memory"]["weights_bytes"] > 0

    again = tmp_path / "again"  # same seed, same model, bit for bit
    assert _poses(noise_images, "-o", again, "--expert", "da3", "--checkpoint", full_checkpoint,
                  "--resolution", 56, "--quiet").exit_code == 0
    for f in ("cameras.bin", "images.bin"):
        assert (again / "sparse" / "0" / f).read_bytes() == (workspace / "sparse" / "0" / f).read_bytes()


def test_auto_announces_da3_and_uses_the_upstream_default_resolution(full_checkpoint, noise_images, tmp_path,
                                                                     monkeypatch):
    monkeypatch.setenv(poses.ENV_DA3_CHECKPOINT, str(full_checkpoint))
    result = _poses(noise_images, "-o", tmp_path / "ws", "--max-views", 2)
    assert result.exit_code == 0, result.output
    assert sum("expert: da3 (checkpoint" in line for line in result.output.splitlines()) == 1
    assert _sidecar(tmp_path / "ws")["backend"]["network_size"] == [504, 378]  # 64x48, long side to 504


def test_camera_mode_single_averages_and_intrinsics_replace_k(full_checkpoint, noise_images, tmp_path):
    args = ["--expert", "da3", "--checkpoint", full_checkpoint, "--resolution", 56, "--quiet"]
    assert _poses(noise_images, "-o", tmp_path / "per", *args).exit_code == 0
    assert _poses(noise_images, "-o", tmp_path / "single", "--camera-mode", "single", *args).exit_code == 0
    per = pycolmap.Reconstruction(str(tmp_path / "per" / "sparse" / "0"))
    single = pycolmap.Reconstruction(str(tmp_path / "single" / "sparse" / "0"))
    assert len(single.cameras) == 1
    mean = np.mean([c.params for c in per.cameras.values()], axis=0)
    np.testing.assert_allclose(next(iter(single.cameras.values())).params, mean, rtol=1e-12)
    for name, im in _by_name(single).items():  # the poses do not depend on the camera mode
        np.testing.assert_allclose(im.cam_from_world().matrix(), _by_name(per)[name].cam_from_world().matrix(),
                                   atol=1e-12)

    result = _poses(noise_images, "-o", tmp_path / "given", "--intrinsics", "50,51,30.5,20", *args[:-1])
    assert result.exit_code == 0, result.output
    assert "replace the predicted intrinsics" in result.output
    given = pycolmap.Reconstruction(str(tmp_path / "given" / "sparse" / "0"))
    assert [tuple(c.params) for c in given.cameras.values()] == [(50.0, 51.0, 30.5, 20.0)]
    assert _sidecar(tmp_path / "given")["backend"]["intrinsics"].startswith("given")


def test_depth_writes_one_exr_per_image_in_the_model_units(full_checkpoint, noise_images, tmp_path):
    workspace = tmp_path / "ws"
    result = _poses(noise_images, "-o", workspace, "--expert", "da3", "--checkpoint", full_checkpoint,
                    "--resolution", 56, "--depth", "--quiet")
    assert result.exit_code == 0, result.output
    names = list_images(noise_images)
    # The network's own depth, resized to the stored size, times the scale the stage applied to the model.
    geometry, _ = load_da3(full_checkpoint, prune=False, ref_view_strategy="saddle_balanced")
    views = load_views(noise_images, names, 56, resize="upper-bound")
    with torch.inference_mode():
        raw = geometry(views.images[None])["depth"][0, :, None]
    w, h = NOISE_SIZE
    expected = F.interpolate(raw, size=(h, w), mode="bilinear", align_corners=False)[:, 0].numpy()
    scale = _sidecar(workspace)["scale_applied"]
    for i, name in enumerate(names):
        buf = oiio.ImageBuf(str(workspace / "depth" / output_name(name, ".exr")))  # named as render's maps
        depth = buf.get_pixels(oiio.FLOAT).reshape(h, w)
        assert np.isfinite(depth).all() and (depth > 0).all()
        np.testing.assert_allclose(depth, expected[i] * scale, rtol=1e-5)


def test_memory_guard_refuses_with_exit_6(full_checkpoint, noise_images, tmp_path, monkeypatch):
    assert da3_run.available_memory(torch.device("cpu")) > 0  # Linux: MemAvailable
    monkeypatch.setattr(da3_run, "available_memory", lambda device: 1024)
    result = _poses(noise_images, "-o", tmp_path / "ws", "--expert", "da3", "--checkpoint", full_checkpoint,
                    "--resolution", 56)
    assert result.exit_code == 6, result.output
    line = _error_line(result)
    assert "4 views at 56x42" in line and "only 0.0 MiB is available" in line
    assert "--max-views" in line and "--resolution" in line
    assert not (tmp_path / "ws").exists()


def test_estimate_grows_with_views_and_resolution():
    cpu = torch.device("cpu")  # the real available memory: the tiny preset always fits
    small = da3_run.check_da3_memory("da3-tiny-l", 4, 56, 56, cpu, with_head=False)
    more_views = da3_run.check_da3_memory("da3-tiny-l", 8, 56, 56, cpu, with_head=False)
    larger = da3_run.check_da3_memory("da3-tiny-l", 4, 112, 112, cpu, with_head=True)
    assert small["weights_bytes"] == more_views["weights_bytes"] < larger["weights_bytes"]
    assert small["estimate_bytes"] < more_views["estimate_bytes"] < larger["estimate_bytes"]
    bf16 = da3_run.check_da3_memory("da3-tiny-l", 4, 56, 56, cpu, with_head=False, autocast_dtype=torch.bfloat16)
    assert bf16["weights_bytes"] == small["weights_bytes"] and bf16["estimate_bytes"] < small["estimate_bytes"]


# ------------------------------------------------------------------------------ refusals (nothing written)
def test_depth_is_refused_for_a_pruned_checkpoint(programmed_checkpoint, noise_images, tmp_path):
    result = _poses(noise_images, "-o", tmp_path / "ws", "--expert", "da3", "--checkpoint", programmed_checkpoint,
                    "--depth")
    assert result.exit_code == 2, result.output
    assert "no DualDPT depth head" in _error_line(result)
    assert not (tmp_path / "ws").exists()


def test_depth_is_refused_without_da3(noise_images, tmp_path):
    result = _poses(noise_images, "-o", tmp_path / "ws", "--expert", "sfm", "--depth")
    assert result.exit_code == 2 and "--depth needs the DA3 expert" in _error_line(result)
    assert not (tmp_path / "ws").exists()


# ---------------------------------------------------------------------- programmed network, rendered scene
def _check_programmed_cameras(workspace, scene, pose_atol: float) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction(str(workspace / "sparse" / "0"))
    images = _by_name(rec)
    assert sorted(images) == scene["names"]
    rel = scene["relative"].numpy()
    scale = 1.0 / np.linalg.norm(rel[:, :3, 3], axis=-1).max()  # farthest centre at distance 1
    for name, c2w in zip(scene["names"], rel):
        expected = np.linalg.inv(c2w)
        expected[:3, 3] *= scale
        np.testing.assert_allclose(images[name].cam_from_world().matrix(), expected[:3], atol=pose_atol)
    W, H = scene["size"]
    for cam in rec.cameras.values():
        assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (W, H)
    return rec


def test_programmed_network_gives_the_rendered_cameras_and_tracks(programmed_checkpoint, scene, tmp_path):
    workspace = tmp_path / "ws"
    result = _poses(scene["images"], "-o", workspace, "--expert", "da3", "--checkpoint", programmed_checkpoint,
                    "--triangulate", "--json")
    assert result.exit_code == 0, result.output
    rec = _check_programmed_cameras(workspace, scene, pose_atol=1e-5)
    K = scene["K"].numpy()
    for cam in rec.cameras.values():  # the crop offset is undone: cx = (112 + 37) * 320 / 299, not 160
        np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=1e-5)
    assert K[0, 2] != pytest.approx(scene["size"][0] / 2, abs=0.1)
    assert rec.num_points3D() > 60
    assert min(p.track.length() for p in rec.points3D.values()) >= 2
    assert rec.compute_mean_reprojection_error() < 1.0
    backend = _sidecar(workspace)["backend"]
    assert backend["checkpoint_kind"] == "2Xplat geometry expert (pruned)" and backend["preset"] == "da3-tiny-l"
    assert backend["network_size"] == [224, 224] and backend["network_reference_strategy"] == "middle"
    assert "triangulate" in _sidecar(workspace)["timings"]


def test_bundle_adjustment_runs_on_the_tracks(programmed_checkpoint, scene, tmp_path, capfd):
    workspace = tmp_path / "ws"
    result = _poses(scene["images"], "-o", workspace, "--expert", "da3", "--checkpoint", programmed_checkpoint,
                    "--ba", "--text")
    assert result.exit_code == 0, result.output
    native = capfd.readouterr().err  # what pycolmap/Ceres wrote to the process's stderr themselves
    assert "bundle_adjustment" not in native and "Elapsed time" not in native, native
    assert "triangulating SIFT matches first" in result.output
    record = _sidecar(workspace)
    assert "bundle_adjust" in record["timings"] and record["mean_reprojection_error_px"] < 1.0
    rec = pycolmap.Reconstruction(str(workspace / "sparse" / "0"))
    assert rec.num_points3D() > 60
    # The cameras were exact already: BA keeps the intrinsics and moves the rotations by well under a degree
    # (measured: at most 0.53° over these short baselines, where depth and rotation trade off).
    K = scene["K"].numpy()
    for cam in rec.cameras.values():
        np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=1e-5)
    for name, c2w in zip(scene["names"], scene["relative"]):
        R = torch.from_numpy(_by_name(rec)[name].cam_from_world().rotation.matrix())
        assert float(torch.rad2deg(rotation_angle(R @ c2w[:3, :3]))) < 1.0


# ------------------------------------------------------------------------------------------------- precision
def test_precision_bf16_runs_the_backbone_in_bf16_on_the_cpu(programmed_checkpoint, scene, tmp_path):
    """Issue 9 §8: ``--precision bf16`` is honoured on the CPU (autocast), ``auto`` there is fp32."""
    args = [scene["images"], "--expert", "da3", "--checkpoint", programmed_checkpoint, "--quiet"]
    runs = {}
    for precision in ("auto", "fp32", "bf16"):
        workspace = tmp_path / precision
        result = _poses(*args, "-o", workspace, "--precision", precision, "--json")
        assert result.exit_code == 0, result.output
        summary = json.loads(result.stdout[result.stdout.index("{"):])
        record = _sidecar(workspace)
        expected = "bf16" if precision == "bf16" else "fp32"
        assert summary["precision"] == record["precision"] == record["backend"]["precision"] == expected
        assert record["options"]["precision"] == precision
        runs[precision] = workspace / "sparse" / "0"
    for f in ("cameras.bin", "images.bin"):  # auto on the CPU is fp32, bit for bit
        assert (runs["auto"] / f).read_bytes() == (runs["fp32"] / f).read_bytes()
    # bf16 keeps ~3 significant digits in the backbone: the cameras move, but only a little (measured: poses
    # 0.009 at unit scale, intrinsics 0.1%); the programmed fp32 network reproduces the rendered cameras.
    fp32 = _check_programmed_cameras(tmp_path / "fp32", scene, pose_atol=1e-5)
    bf16 = _check_programmed_cameras(tmp_path / "bf16", scene, pose_atol=0.05)
    poses_moved = max(np.abs(_by_name(bf16)[n].cam_from_world().matrix() - im.cam_from_world().matrix()).max()
                      for n, im in _by_name(fp32).items())
    assert poses_moved > 1e-5
    for a, b in zip(fp32.cameras.values(), bf16.cameras.values()):
        np.testing.assert_allclose(b.params, a.params, rtol=1e-2)


def test_unknown_precision_is_a_usage_error(programmed_checkpoint, scene, tmp_path):
    result = _poses(scene["images"], "-o", tmp_path / "ws", "--expert", "da3", "--checkpoint",
                    programmed_checkpoint, "--precision", "fp16")
    assert result.exit_code == 2, result.output
    assert "--precision fp16: expected one of auto, fp32, bf16" in _error_line(result)
    assert not (tmp_path / "ws").exists()


def test_binary_model_keeps_names_with_whitespace(full_checkpoint, noise_images, tmp_path):
    """Issue 9 §3: only the text format cannot hold "my photo.png"; the binary default keeps it whole."""
    images = tmp_path / "images"
    images.mkdir()
    for i, name in enumerate(["000.png", "002.png"]):
        (images / f"my photo {i}.png").write_bytes((noise_images / name).read_bytes())
    workspace = tmp_path / "ws"
    result = _poses(images, "-o", workspace, "--expert", "da3", "--checkpoint", full_checkpoint, "--resolution", 56)
    assert result.exit_code == 0, result.output
    rec = pycolmap.Reconstruction(str(workspace / "sparse" / "0"))
    assert sorted(_by_name(rec)) == ["my photo 0.png", "my photo 1.png"]
    assert _poses(images, "-o", tmp_path / "text", "--expert", "da3", "--checkpoint", full_checkpoint,
                  "--text").exit_code == 2


def test_depth_refuses_two_images_of_one_stem_before_any_work(full_checkpoint, noise_images, tmp_path):
    images = tmp_path / "images"
    shutil.copytree(noise_images, images)
    shutil.copy(images / "000.png", images / "001.png")  # 001.jpg and 001.png would both give depth/001.exr
    result = _poses(images, "-o", tmp_path / "ws", "--expert", "da3", "--checkpoint", full_checkpoint, "--depth")
    assert result.exit_code == 3 and "'001.jpg' and '001.png' would share the depth map '001.exr'" in result.output
    assert not (tmp_path / "ws").exists()


def test_a_degenerate_prediction_is_visible(capsys):
    from twoxplat.cameras import Cameras
    from twoxplat.errors import ReconstructionError
    from twoxplat.experts.geometry.da3.run import _check_prediction

    def cams(fx):
        K = torch.tensor([[[f, 0, 32.0], [0, f, 24.0], [0, 0, 1]] for f in fx], dtype=torch.float64)
        n = len(fx)
        return Cameras(names=[f"{i}.png" for i in range(n)], w2c=torch.eye(4, dtype=torch.float64).repeat(n, 1, 1),
                       K=K, width=torch.full((n,), 64), height=torch.full((n,), 48))

    console.set_quiet(False)
    _check_prediction(cams([50.0, 60.0]))  # 65° and 56° wide: fine
    assert "warning" not in capsys.readouterr().err
    _check_prediction(cams([50.0, 1.89e8]))  # the random-weights case of issue 10
    err = capsys.readouterr().err
    assert "implausible field of view for 1 of 2 images (e.g. '1.png'" in err and "1.89e+08 px" in err
    with pytest.raises(ReconstructionError, match="non-finite cameras for 1 of 2 images"):
        _check_prediction(cams([50.0, float("nan")]))
