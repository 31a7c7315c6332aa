"""DA3 numerics against the official fixtures (README §5, tolerances §6.4).

Models: |a - b| <= 1e-4 + 1e-4·|b|; pure functions: 1e-5 + 1e-5·|b|; reference indices exactly.
Intermediates are taken with forward hooks, so the model code carries no tracing.
"""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from twoxplat.cameras import intrinsics_matrix, invert_se3
from twoxplat.experts.geometry.da3.model import (
    decode_pose_encoding,
    dualdpt_position_embedding,
    normalize_extrinsics_like_api,
)
from twoxplat.experts.geometry.da3.load import load_da3
from twoxplat.experts.geometry.da3.normalize import normalize_predicted_cameras, run_da3_and_normalize


def close_model(actual, expected):
    torch.testing.assert_close(actual.reshape(expected.shape), expected, rtol=1e-4, atol=1e-4)


def close_function(actual, expected):
    torch.testing.assert_close(actual.reshape(expected.shape), expected, rtol=1e-5, atol=1e-5)


def fixture(folder):
    return load_file(folder / "inputs.safetensors"), load_file(folder / "outputs.safetensors")


class Recorder:
    """Forward hooks that store module inputs/outputs by name (lists for modules called repeatedly)."""

    def __init__(self):
        self.values: dict[str, object] = {}
        self.handles = []

    def output(self, module, name, many=False):
        def hook(_, args, out):
            self._put(name, out, many)

        self.handles.append(module.register_forward_hook(hook))

    def input(self, module, name):
        self.handles.append(module.register_forward_pre_hook(lambda _, args: self._put(name, args[0], False)))

    def _put(self, name, value, many):
        if many:
            self.values.setdefault(name, []).append(value)
        else:
            self.values[name] = value

    def remove(self):
        for h in self.handles:
            h.remove()


def hook_blocks(rec: Recorder, vit, with_inputs: bool = True):
    rec.output(vit.patch_embed, "patch_embed_out")
    for i, block in enumerate(vit.blocks):
        rec.output(block, f"block{i}_out")
        if with_inputs:
            rec.input(block, f"block{i}_in")


# ------------------------------------------------------------------------------------- twoxplat_tiny
@pytest.fixture(scope="module")
def geometry_case(conformance_dir):
    geometry, _ = load_da3(conformance_dir / "models/twoxplat_tiny/weights.safetensors")
    inputs, expected = fixture(conformance_dir / "models/twoxplat_tiny/geometry_6views_42x56")
    rec = Recorder()
    hook_blocks(rec, geometry.model.backbone.pretrained)
    with torch.no_grad():
        result = run_da3_and_normalize(geometry, inputs["images"][:, :4], inputs["images"][:, 4:])
    rec.remove()
    return geometry, inputs, expected, rec.values, result


def test_geometry_blocks(geometry_case):
    geometry, inputs, expected, values, _ = geometry_case
    normalized = geometry.normalize(inputs["images"])
    close_model(normalized, expected["normalized_images"])
    close_model(geometry.model.backbone.pretrained.prepare_tokens(normalized), expected["tokens_after_pos_embed"])
    for name in ["patch_embed_out"] + [f"block{i}_{io}" for i in range(6) for io in ("in", "out")]:
        close_model(values[name], expected[name])


def test_geometry_features_and_cameras(geometry_case):
    _, _, expected, _, result = geometry_case
    pred = result["prediction"]
    assert pred["ref_view"].tolist() == [3, 3]
    for j in range(4):
        close_model(pred["features"].patch_tokens[j], expected[f"feat{j}_patch_tokens"])
        close_model(pred["features"].cam_tokens[j], expected[f"feat{j}_cam_token"])
    close_model(pred["features"].cam_tokens[-1], expected["cam_dec_in"])
    pose = pred["pose_encoding"]
    close_model(pose, expected["pose_encoding"])
    close_model(pose[..., :3], expected["pose_T"])
    close_model(pose[..., 3:7], expected["pose_quat_xyzw"])
    close_model(pose[..., 7], expected["pose_fov_h"])
    close_model(pose[..., 8], expected["pose_fov_w"])
    close_model(pred["c2w"], expected["c2w"])
    close_model(pred["fxfycxcy"], expected["fxfycxcy"])
    for name in ("input_c2w_norm", "target_c2w_norm"):
        close_model(result[name.removesuffix("_norm")], expected[name])
    for name in ("input_fxfycxcy", "target_fxfycxcy"):
        close_model(result[name], expected[name])


def test_reorder_equals_slot_assignment(geometry_case):
    """Quirk 8: "reorder, run, restore" equals giving camera-token slot 0 to view S//2 where it stands."""
    geometry, inputs, expected, _, _ = geometry_case
    vit = geometry.model.backbone.pretrained
    images = geometry.normalize(inputs["images"])
    B, S = images.shape[:2]
    # slot assignment by hand: the pose-conditioned path writes these tokens into slot 0 without reordering
    slots = torch.ones(B, S, dtype=torch.long)
    slots[:, S // 2] = 0
    with torch.no_grad():
        feats = vit(images, cam_token=vit.camera_token[0][slots])
    torch.testing.assert_close(feats.cam_tokens[-1], expected["cam_dec_in"], rtol=0, atol=1e-5)


def test_e2e_predicted_cameras(geometry_case, conformance_dir):
    """The geometry half of e2e_pred_cams_112: 2 inputs + 2 targets at 112x112, reference view 2."""
    geometry = geometry_case[0]
    inputs, expected = fixture(conformance_dir / "models/twoxplat_tiny/e2e_pred_cams_112")
    with torch.no_grad():
        result = run_da3_and_normalize(geometry, inputs["input_image"], inputs["target_image"])
    assert result["prediction"]["ref_view"].tolist() == [2]
    close_model(result["input_c2w"], expected["pred_i_c2w"])
    close_model(result["target_c2w"], expected["pred_t_c2w"])
    close_model(result["input_fxfycxcy"], expected["pred_i_fxfycxcy"])
    close_model(result["target_fxfycxcy"], expected["pred_t_fxfycxcy"])


# ---------------------------------------------------------------------------------- da3_tiny_l_file
def test_da3_tiny_l_file_cameras(conformance_dir):
    folder = conformance_dir / "models/da3_tiny_l_file"
    geometry, _ = load_da3(folder / "weights.safetensors")
    inputs, expected = fixture(folder)
    with torch.no_grad():
        pred = geometry(inputs["images"])
    assert pred["ref_view"].tolist() == [1]
    close_model(pred["c2w"], expected["c2w"])
    close_model(pred["fxfycxcy"], expected["fxfycxcy"])
    pose = pred["pose_encoding"]
    close_model(pose[..., :3], expected["pose_T"])
    close_model(pose[..., 3:7], expected["pose_quat_xyzw"])
    close_model(pose[..., 7], expected["pose_fov_h"])
    close_model(pose[..., 8], expected["pose_fov_w"])


# ------------------------------------------------------------------------------------- da3_tiny_full
@pytest.fixture(scope="module")
def full_case(conformance_dir):
    folder = conformance_dir / "models/da3_tiny_full"
    geometry, _ = load_da3(folder / "weights.safetensors", prune=False)
    inputs, expected = fixture(folder)
    return geometry.model, inputs, expected


def hook_head(rec: Recorder, head):
    s = head.scratch
    rec.output(head.norm, "norm", many=True)
    for j in range(4):
        rec.output(head.projects[j], f"project{j}")
        rec.output(head.resize_layers[j], f"resize{j}")
        rec.output(getattr(s, f"layer{j + 1}_rn"), f"layer{j + 1}_rn")
        rec.output(getattr(s, f"refinenet{j + 1}"), f"refinenet{j + 1}")
        rec.output(getattr(s, f"refinenet{j + 1}_aux"), f"refinenet{j + 1}_aux")
    rec.output(s.output_conv1, "output_conv1")
    rec.input(s.output_conv2, "output_conv2_in")
    rec.output(s.output_conv2, "output_conv2_out")
    rec.output(s.output_conv1_aux[3], "output_conv1_aux3")
    rec.input(s.output_conv2_aux[3], "output_conv2_aux3_in")
    rec.output(s.output_conv2_aux[3], "output_conv2_aux3_out")


def check_network_outputs(pred, values, expected, case):
    for i in range(6):
        close_model(values[f"block{i}_out"], expected[f"{case}/block{i}_out"])
    for j in range(4):
        close_model(pred["features"].patch_tokens[j], expected[f"{case}/feat{j}_patch_tokens"])
        close_model(pred["features"].cam_tokens[j], expected[f"{case}/feat{j}_cam_token"])
    close_model(values["fov"], expected[f"{case}/fov_preactivation"])
    for name in ("pose_encoding", "depth", "depth_conf", "ray", "ray_conf"):
        close_model(pred[name][0], expected[f"{case}/{name}"])
    close_model(pred["w2c"][0, :, :3], expected[f"{case}/extrinsics_w2c"])
    close_model(pred["K"][0], expected[f"{case}/intrinsics"])


def test_full_images_only(full_case):
    net, inputs, expected = full_case
    rec = Recorder()
    hook_blocks(rec, net.backbone.pretrained, with_inputs=False)
    hook_head(rec, net.head)
    rec.output(net.cam_dec.fc_fov[0], "fov")
    with torch.no_grad():
        pred = net(inputs["images_normalized"])  # upstream default strategy: saddle_balanced
    rec.remove()
    values = rec.values
    assert torch.equal(pred["ref_view"], expected["images_only/ref_view_index"])
    check_network_outputs(pred, values, expected, "images_only")
    H, W = inputs["images"].shape[-2:]
    for j in range(4):
        close_model(values["norm"][j], expected[f"images_only/head/norm{j}"])
        project = values[f"project{j}"]
        E = dualdpt_position_embedding(*project.shape[1:], W / H)
        close_model(project + 0.1 * E, expected[f"images_only/head/project{j}_plus_pe"])
    for name in [f"project{j}" for j in range(4)] + [f"resize{j}" for j in range(4)] + [
        f"layer{k}_rn" for k in range(1, 5)] + [f"refinenet{k}{s}" for k in range(1, 5) for s in ("", "_aux")] + [
        "output_conv1", "output_conv2_in", "output_conv2_out", "output_conv1_aux3", "output_conv2_aux3_in",
        "output_conv2_aux3_out",
    ]:
        close_model(values[name], expected[f"images_only/head/{name}"])


@pytest.mark.parametrize("strategy", ["first", "middle"])
def test_full_reference_strategies(full_case, strategy):
    net, inputs, expected = full_case
    with torch.no_grad():
        pred = net(inputs["images_normalized"], ref_view_strategy=strategy)
    case = f"images_only_{strategy}"
    assert torch.equal(pred["ref_view"], expected[f"{case}/ref_view_index"])
    close_model(pred["pose_encoding"][0], expected[f"{case}/pose_encoding"])
    close_model(pred["w2c"][0, :, :3], expected[f"{case}/extrinsics_w2c"])
    close_model(pred["K"][0], expected[f"{case}/intrinsics"])


def test_full_with_poses(full_case):
    net, inputs, expected = full_case
    w2c = normalize_extrinsics_like_api(inputs["extrinsics_w2c"])
    close_model(w2c, expected["with_poses/extrinsics_w2c_api_normalized"])
    rec = Recorder()
    hook_blocks(rec, net.backbone.pretrained, with_inputs=False)
    enc = net.cam_enc
    rec.input(enc.pose_branch, "cam_enc/pose_encoding")
    rec.output(enc.pose_branch, "cam_enc/pose_branch")
    rec.output(enc.token_norm, "cam_enc/token_norm")
    for i in range(4):
        rec.output(enc.trunk[i], f"cam_enc/trunk{i}")
    rec.output(enc.trunk_norm, "cam_enc/cam_token")
    rec.output(net.cam_dec.fc_fov[0], "fov")
    with torch.no_grad():
        pred = net(inputs["images_normalized"], w2c, inputs["intrinsics"])
    rec.remove()
    assert pred["ref_view"] is None
    for name in ("pose_encoding", "pose_branch", "token_norm", "trunk0", "trunk1", "trunk2", "trunk3", "cam_token"):
        close_model(rec.values[f"cam_enc/{name}"], expected[f"with_poses/cam_enc/{name}"])
    check_network_outputs(pred, rec.values, expected, "with_poses")


def test_full_cam_dec_probe(full_case):
    net, inputs, expected = full_case
    H, W = inputs["images"].shape[-2:]
    rec = Recorder()
    rec.output(net.cam_dec.fc_fov[0], "fov")
    with torch.no_grad():
        pose = net.cam_dec(inputs["cam_dec_probe_tokens"])
    rec.remove()
    close_model(rec.values["fov"][0], expected["cam_dec_probe/fov_preactivation"])
    close_model(pose[0], expected["cam_dec_probe/pose_encoding"])
    c2w, fxfycxcy = decode_pose_encoding(pose, H, W)
    close_model(invert_se3(c2w)[0, :, :3], expected["cam_dec_probe/extrinsics_w2c"])
    close_model(intrinsics_matrix(fxfycxcy)[0], expected["cam_dec_probe/intrinsics"])
    assert fxfycxcy.max() > 1e7  # the ReLU'd negative fov hits the tan clamp


# --------------------------------------------------------------------------------- da3_camera_decode
def test_camera_decode_function(conformance_dir):
    inputs, expected = fixture(conformance_dir / "functions/da3_camera_decode")
    H, W, V = 28, 42, 3
    c2w, fxfycxcy = decode_pose_encoding(inputs["pose_encoding"], H, W)
    close_function(c2w, expected["c2w_4x4"])
    close_function(c2w[..., :3, :], expected["c2w_3x4"])
    close_function(fxfycxcy, expected["fxfycxcy"])
    out = normalize_predicted_cameras(c2w, fxfycxcy, V)
    close_function(out["input_c2w"], expected["input_c2w_norm"])
    close_function(out["target_c2w"], expected["target_c2w_norm"])
    close_function(out["input_fxfycxcy"], expected["input_fxfycxcy"])
    close_function(out["target_fxfycxcy"], expected["target_fxfycxcy"])
    edge_c2w, edge_f = decode_pose_encoding(inputs["edge_pose_encoding"], H, W)
    close_function(edge_c2w[..., :3, :], expected["edge_c2w_3x4"])
    close_function(edge_f, expected["edge_fxfycxcy"])
