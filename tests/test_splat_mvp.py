"""`2xplat splat` with the MVP appearance expert, end to end on a random-weight tiny network (MVP_TINY).

Random weights give meaningless colours but exact geometry: every Gaussian sits on its pixel's ray, so the means
must project back onto the pixel centres of the context views' crops, and a similarity applied to the input model
must carry over to the Gaussians (the normalisation before the network and its inverse afterwards).
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import plyfile
import pytest
import torch
from safetensors.torch import save_file
from typer.testing import CliRunner

from twoxplat import synthetic
from twoxplat.cameras import Cameras, intrinsics_vector, invert_se3, quat_wxyz_to_rotmat
from twoxplat.cli.main import app
from twoxplat.errors import EXIT_BAD_INPUT, EXIT_OK, EXIT_OUT_OF_MEMORY, EXIT_USAGE
from twoxplat.experts.appearance.mvp import load as mvp
from twoxplat.experts.appearance.mvp.model import MVP, MVP_TINY
from twoxplat.experts.appearance.mvp.cost import estimate_peak_memory
from twoxplat.experts.appearance.mvp import run as mvp_run
from twoxplat.experts.appearance.mvp.load import load_mvp
from twoxplat.experts.appearance.mvp.run import predict_world_gaussians
from twoxplat.gaussians import SH_C0, Gaussians
from twoxplat.io.colmap import read_model, write_model
from twoxplat.io.preprocess import load_views
from twoxplat.io.ply import read_ply
from twoxplat.pipeline import splat
from twoxplat.render.scene import render_gaussians

runner = CliRunner()
VIEWS, SIZE = 6, 32  # 6 views of 48x36 -> 32x32 centre crops (a multiple of 4 * patch 4)
INRIA = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", *[f"f_rest_{i}" for i in range(45)],
         "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    example = synthetic.generate(num_views=VIEWS, size=48, seed=0, num_points=300)
    out = tmp_path_factory.mktemp("splat_mvp") / "scene"
    synthetic.write_example(example, out)
    return out


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    """The same random MVP_TINY weights as a training checkpoint (``ema``) and as a safetensors state dict."""
    torch.manual_seed(0)
    state = MVP(MVP_TINY).state_dict()
    folder = tmp_path_factory.mktemp("mvp_weights")
    pt = folder / "ckpt_0000000000000010.pt"
    torch.save({"model": state, "ema": state, "fwdbwd_pass_step": 10, "param_update_step": 10}, pt)
    st = folder / "mvp_tiny.safetensors"
    save_file({k: v.contiguous() for k, v in state.items()}, st)
    return {"pt": pt, "safetensors": st}


def _splat(scene: Path, out: Path, *extra: str, poses: Path | None = None):
    args = ["splat", str(scene / "images"), "--poses", str(poses or scene / "sparse" / "0"), "-o", str(out),
            "--resolution", str(SIZE), *extra]
    return runner.invoke(app, args, catch_exceptions=False)


def _nothing_written(out: Path) -> bool:
    return not out.exists() and not any(p.name.startswith(f".{out.name}") for p in out.parent.iterdir())


@pytest.fixture(scope="module")
def vdo_run(scene, checkpoints, tmp_path_factory):
    out = tmp_path_factory.mktemp("mvp_out") / "scene.ply"
    result = _splat(scene, out, "--checkpoint", str(checkpoints["pt"]), "--prune-opacity", "0")
    return out, result


def test_auto_picks_mvp_and_writes_an_inria_ply(vdo_run):
    out, result = vdo_run
    assert result.exit_code == EXIT_OK, result.output
    assert "appearance expert: mvp" in result.output
    n = VIEWS * SIZE * SIZE
    assert f"wrote {n} Gaussians" in result.output and "mvp: " in result.output  # count and per-stage times
    # one progress line for the forward pass: every transformer block, then the DPT head once (no chunking here)
    layers = sum(MVP_TINY.depths) + 1
    assert f"mvp: forward pass on cpu, fp32: {layers}/{layers} layers in " in result.output
    names = [p.name for p in plyfile.PlyData.read(str(out))["vertex"].properties]
    assert names[:62] == INRIA and names[62:] == [f"opacity_sh_{i}" for i in range(9)]
    g = read_ply(out)
    assert len(g) == n and g.opacity_sh.shape == (n, 9)
    torch.testing.assert_close(g.opacity_logits, 0.28209479177387814 * g.opacity_sh[:, 0])  # view-averaged logit
    assert g.metadata["expert"] == "mvp" and g.metadata["stats"]["group_size"] == 2


def test_gaussians_lie_on_the_pixel_rays_of_the_crops(scene, vdo_run):
    out, _ = vdo_run
    g = read_ply(out)
    cams = read_model(scene / "sparse" / "0").cameras
    K = load_views(scene / "images", cams, SIZE).K  # intrinsics of the centre crops
    rows, cols = torch.meshgrid(torch.arange(SIZE), torch.arange(SIZE), indexing="ij")
    pixels = torch.stack([cols, rows], -1).reshape(-1, 2).double() + 0.5
    for i in range(VIEWS):
        means = g.means[i * SIZE * SIZE : (i + 1) * SIZE * SIZE].double()
        cam = means @ cams.w2c[i, :3, :3].T + cams.w2c[i, :3, 3]
        assert (cam[:, 2] > 0).all()  # in front of the camera
        uv = cam @ K[i].T
        torch.testing.assert_close(uv[:, :2] / uv[:, 2:], pixels, atol=2e-2, rtol=0)


def _crops(scene: Path, names: list[int]) -> Cameras:
    cams = read_model(scene / "sparse" / "0").cameras.select(names)
    K = load_views(scene / "images", cams, SIZE).K
    return Cameras(cams.names, cams.w2c, K, torch.full((len(names),), SIZE), torch.full((len(names),), SIZE))


def test_the_ply_renders_what_the_network_predicted(vdo_run, scene, checkpoints):
    """Recomputed here from the checkpoint and the crops: the written .ply (view-dependent opacity included)
    renders the same images as the in-memory prediction, so nothing is lost or transformed on the way out."""
    out, _ = vdo_run
    cams = read_model(scene / "sparse" / "0").cameras
    loaded = load_views(scene / "images", cams, SIZE)
    predicted = predict_world_gaussians(load_mvp(str(checkpoints["pt"])), loaded.images, cams.c2w,
                                        intrinsics_vector(loaded.K))
    crops = _crops(scene, [0, 3])
    rgb = render_gaussians(read_ply(out), crops, render_mode="RGB")["rgb"]
    expected = render_gaussians(predicted, crops, render_mode="RGB")["rgb"]
    torch.testing.assert_close(rgb, expected, atol=1e-5, rtol=0)
    assert rgb.shape == (2, SIZE, SIZE, 3) and float(rgb.std()) > 0.01 and not torch.equal(rgb[0], rgb[1])


def test_each_gaussian_renders_its_color_at_its_source_pixel(vdo_run, scene):
    """Opaque and shrunk to a fraction of a pixel, every other Gaussian of view 2 (so that neighbours, 2 px away,
    barely overlap) shows exactly its own colour at its own pixel of view 2: the .ply is pixel-aligned for the
    renderer too, rows and columns the right way round."""
    out, _ = vdo_run
    g = read_ply(out)
    view, n = 2, SIZE * SIZE
    grid = torch.arange(view * n, (view + 1) * n).reshape(SIZE, SIZE)[::2, ::2]
    own = g.subset(grid.reshape(-1))
    camera = _crops(scene, [view])
    depth = (own.means.double() @ camera.w2c[0, :3, :3].T + camera.w2c[0, :3, 3])[:, 2]
    pixel = depth / camera.K[0, 0, 0]  # the world size of one pixel at each Gaussian's depth
    dots = Gaussians(own.means, own.quats, (0.2 * pixel).log().float()[:, None].expand(-1, 3).contiguous(),
                     torch.full((len(own),), 12.0), own.sh[:, :1].contiguous())
    rgb = render_gaussians(dots, camera, render_mode="RGB")["rgb"][0, ::2, ::2].reshape(-1, 3)
    color = (0.5 + SH_C0 * own.sh[:, 0]).clamp_min(0)
    torch.testing.assert_close(rgb, color.clamp_max(1), atol=0.02, rtol=0)


def test_no_vdo_keeps_the_static_logit_and_safetensors_load_the_same(scene, checkpoints, vdo_run, tmp_path):
    out = tmp_path / "static.ply"
    result = _splat(scene, out, "--expert", "mvp", "--checkpoint", str(checkpoints["safetensors"]),
                    "--prune-opacity", "0", "--no-vdo")
    assert result.exit_code == EXIT_OK, result.output
    static, vdo = read_ply(out), read_ply(vdo_run[0])
    assert static.opacity_sh is None
    assert "opacity_sh_0" not in [p.name for p in plyfile.PlyData.read(str(out))["vertex"].properties]
    torch.testing.assert_close(static.means, vdo.means)
    torch.testing.assert_close(static.opacity_logits, vdo.opacity_logits)


def _similar_model(scene: Path, dest: Path, scale: float, R: torch.Tensor, t: torch.Tensor) -> Path:
    """The scene's COLMAP model after the world similarity x' = scale·R·x + t."""
    cams = read_model(scene / "sparse" / "0").cameras
    c2w = cams.c2w.clone()
    c2w[:, :3, 3] = scale * c2w[:, :3, 3] @ R.T + t
    c2w[:, :3, :3] = R @ c2w[:, :3, :3]
    moved = Cameras(cams.names, invert_se3(c2w), cams.K, cams.width, cams.height)
    return write_model(moved, dest, text=True, camera_mode="single")


def test_output_follows_a_similarity_of_the_input_model(scene, checkpoints, vdo_run, tmp_path):
    """Means, scales and rotations map back exactly: a similar input model gives the similar Gaussians."""
    scale, angle = 3.0, 0.7
    R = torch.tensor([[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0],
                      [0.0, 0.0, 1.0]], dtype=torch.float64)
    t = torch.tensor([1.5, -2.0, 0.5], dtype=torch.float64)
    poses = _similar_model(scene, tmp_path / "moved", scale, R, t)
    out = tmp_path / "moved.ply"
    result = _splat(scene, out, "--checkpoint", str(checkpoints["pt"]), "--prune-opacity", "0", poses=poses)
    assert result.exit_code == EXIT_OK, result.output
    moved, ref = read_ply(out), read_ply(vdo_run[0])
    expected = (scale * ref.means.double() @ R.T + t).float()
    torch.testing.assert_close(moved.means, expected, atol=1e-3 * float(expected.abs().max()), rtol=0)
    torch.testing.assert_close(moved.log_scales, ref.log_scales + math.log(scale), atol=1e-4, rtol=0)
    rot_moved = quat_wxyz_to_rotmat(torch.nn.functional.normalize(moved.quats.double(), dim=-1))
    rot_ref = quat_wxyz_to_rotmat(torch.nn.functional.normalize(ref.quats.double(), dim=-1))
    torch.testing.assert_close(rot_moved, R @ rot_ref, atol=1e-3, rtol=0)
    torch.testing.assert_close(moved.opacity_logits, ref.opacity_logits, atol=1e-4, rtol=0)


def test_odd_view_count_repeats_the_last_view(scene, checkpoints, tmp_path):
    out = tmp_path / "three.ply"
    result = _splat(scene, out, "--checkpoint", str(checkpoints["pt"]), "--prune-opacity", "0",
                    "--views", "0000.png,0002.png,0004.png")
    assert result.exit_code == EXIT_OK, result.output
    assert "'0004.png' is repeated 1x" in result.output
    g = read_ply(out)
    assert len(g) == 3 * SIZE * SIZE and g.metadata["stats"]["repeated_last_view"] == 1


def test_max_gaussians_refuses_before_running(scene, checkpoints, tmp_path):
    out = tmp_path / "big.ply"
    result = _splat(scene, out, "--checkpoint", str(checkpoints["pt"]), "--max-gaussians", "1000")
    assert result.exit_code == EXIT_USAGE and "--max-gaussians 1,000" in result.output
    assert f"{VIEWS * SIZE * SIZE:,} Gaussians" in result.output
    assert _nothing_written(out)


def test_memory_guard_refuses_when_nothing_fits(scene, checkpoints, tmp_path, monkeypatch):
    monkeypatch.setattr(mvp_run, "available_memory", lambda device: 64 * 2**20)
    out = tmp_path / "oom.ply"
    result = _splat(scene, out, "--checkpoint", str(checkpoints["pt"]))
    assert result.exit_code == EXIT_OUT_OF_MEMORY
    assert "mvp: 6 views at 32x32 need about" in result.output and "64.0 MiB is available" in result.output
    assert _nothing_written(out)


def test_memory_guard_chunks_the_head_when_the_whole_pass_does_not_fit(monkeypatch):
    weights = sum(p.numel() for p in MVP(MVP_TINY).parameters()) * 4
    whole = estimate_peak_memory(MVP_TINY, 6, SIZE, SIZE) - weights
    monkeypatch.setattr(mvp_run, "available_memory", lambda device: whole - 1)
    memory = mvp_run.check_mvp_memory(MVP_TINY, 6, SIZE, torch.device("cpu"))
    assert memory["dpt_chunk"] == 4 and memory["available_bytes"] == whole - 1


def test_mismatched_checkpoint_lists_the_keys(scene, checkpoints, tmp_path):
    state = MVP(MVP_TINY).state_dict()
    state["stage1.0.ln_extra.weight"] = state.pop("stage1.0.ln1.weight")
    bad = tmp_path / "bad.safetensors"
    save_file({k: v.contiguous() for k, v in state.items()}, bad)
    out = tmp_path / "bad.ply"
    result = _splat(scene, out, "--expert", "mvp", "--checkpoint", str(bad))
    assert result.exit_code == EXIT_BAD_INPUT
    assert str(bad) in result.output and "weights do not fit MVP" in result.output
    assert "missing" in result.output and "stage1." in result.output
    assert _nothing_written(out)


def test_resolution_must_fit_the_patch_grid(scene, checkpoints, tmp_path):
    out = tmp_path / "res.ply"
    result = _splat(scene, out, "--checkpoint", str(checkpoints["pt"]), "--resolution", "40")
    assert result.exit_code == EXIT_USAGE and "--resolution 40" in result.output and "16" in result.output
    assert _nothing_written(out)


def test_group_padding():
    assert [mvp_run.group_padding(v, 2) for v in (2, 3, 4, 5)] == [0, 1, 0, 1]
    assert [mvp_run.group_padding(v, 4) for v in (4, 5, 6, 7)] == [0, 3, 2, 1]


def test_auto_finds_the_mvp_file_in_the_hub_cache(checkpoints, tmp_path, monkeypatch):
    """The 2Xplat hub repo holds several checkpoints (and the DA3 safetensors): with only the MVP init file of the
    appearance files present, it is the one taken."""
    snapshot = tmp_path / "hub" / "models--HwasikJeong--2Xplat" / "snapshots" / "abc123"
    snapshot.mkdir(parents=True)
    (snapshot.parents[1] / "refs").mkdir()
    (snapshot.parents[1] / "refs" / "main").write_text("abc123")
    for name in ("da3_giant.safetensors", "da3_large.safetensors", "2xplat_v2_hr.pt"):
        (snapshot / name).write_bytes(b"\0")
    (snapshot / "mvp_dl3dv_lr.pt").symlink_to(checkpoints["pt"])
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    assert splat.resolve_expert(splat.SplatConfig()) == ("mvp", str(snapshot / "mvp_dl3dv_lr.pt"))
    assert splat.resolve_expert(splat.SplatConfig(expert="classical")) == ("classical", None)


def test_the_same_seed_gives_the_same_bytes(scene, checkpoints, vdo_run, tmp_path):
    out = tmp_path / "again.ply"
    result = _splat(scene, out, "--checkpoint", str(checkpoints["pt"]), "--prune-opacity", "0")
    assert result.exit_code == EXIT_OK, result.output
    assert hashlib.sha256(out.read_bytes()).digest() == hashlib.sha256(vdo_run[0].read_bytes()).digest()
    header = out.read_bytes().split(b"end_header")[0].decode()
    assert "seconds" not in header and "available_bytes" not in header  # timings and free memory: JSON only


def test_precision_sets_the_inference_dtype(scene, checkpoints, tmp_path, monkeypatch):
    """auto and fp32 run float32 on the CPU; bf16 really runs the network under bf16 autocast (its linear layers
    give bfloat16), which moves the Gaussians a little but not far."""
    dtypes: set[torch.dtype] = set()
    real_load = mvp.load_mvp

    def load_and_watch(*args, **kwargs):
        model = real_load(*args, **kwargs)
        for module in model.modules():
            if isinstance(module, torch.nn.Linear):
                module.register_forward_hook(lambda m, i, o: dtypes.add(o.dtype))
        return model

    monkeypatch.setattr(mvp, "load_mvp", load_and_watch)
    runs = {}
    for precision in ("auto", "fp32", "bf16"):
        dtypes.clear()
        out = tmp_path / f"{precision}.ply"
        config = splat.SplatConfig(expert="mvp", checkpoint=str(checkpoints["pt"]), resolution=SIZE,
                                   prune_opacity=0.0, precision=precision, device="cpu")
        summary = splat.main(scene / "images", scene / "sparse" / "0", out, config)
        runs[precision] = (set(dtypes), summary["stats"]["precision"], read_ply(out))
    assert runs["auto"][:2] == runs["fp32"][:2] == ({torch.float32}, "fp32")
    assert runs["bf16"][:2] == ({torch.bfloat16}, "bf16")
    fp32, bf16 = runs["fp32"][2], runs["bf16"][2]
    assert torch.equal(runs["auto"][2].means, fp32.means) and not torch.equal(bf16.means, fp32.means)
    scale = float((fp32.means - fp32.means.mean(0)).norm(dim=-1).median())
    assert float((bf16.means - fp32.means).norm(dim=-1).median()) < 0.02 * scale
