"""Hub ids resolve to the published file each expert loads (twoxplat.experts.hub), and with the 2Xplat snapshot in
the local hub cache ``poses``, ``splat`` and ``run`` use both of its experts with no flags, at 224 px.

The cache is built like ``huggingface-cli download`` leaves it (``models--OWNER--NAME/snapshots/<rev>/`` and
``refs/main``); the 2Xplat file is a tiny random TwoExpertModel state dict (MVP_TINY + a pruned da3-tiny-l under
``pose_regressor.model.``) saved as ``{"ema": ...}`` under its published name.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.errors import (
    EXIT_BAD_INPUT, EXIT_MISSING_WEIGHTS, EXIT_USAGE, BadInputError, MissingWeightsError, UsageError,
)
from twoxplat.experts import hub
from twoxplat.experts.checkpoints import resolve_checkpoint, resolve_hub
from twoxplat.experts.geometry.da3.model import DA3Net
from twoxplat.experts.appearance.mvp.model import MVP, MVP_TINY
from twoxplat.io.ply import read_ply
from twoxplat.pipeline import poses, splat
from twoxplat.synthetic import make_example

runner = CliRunner()
REPO = "HwasikJeong/2Xplat"
ALL_FILES = [f.name for f in hub.REPOS[REPO].files]


def _snapshot(cache: Path, repo: str, files: dict[str, bytes | Path]) -> Path:
    root = cache / ("models--" + repo.replace("/", "--"))
    snapshot = root / "snapshots" / "0123abcd"
    snapshot.mkdir(parents=True)
    (root / "refs").mkdir()
    (root / "refs" / "main").write_text("0123abcd")
    for name, content in files.items():
        if isinstance(content, Path):
            (snapshot / name).symlink_to(content)
        else:
            (snapshot / name).write_bytes(content)
    return snapshot


@pytest.fixture()
def cache(tmp_path, monkeypatch) -> Path:
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.delenv(poses.ENV_DA3_CHECKPOINT, raising=False)
    return tmp_path / "hub"


@pytest.fixture(scope="module")
def tiny_2xplat(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    state = dict(MVP(MVP_TINY).state_dict())
    state.update({"pose_regressor.model." + k: v for k, v in DA3Net("da3-tiny-l", prune=True).state_dict().items()})
    path = tmp_path_factory.mktemp("weights") / "2xplat_large_dl3dv_lr.pt"
    torch.save({"ema": state, "param_update_step": 1}, path)
    return path


def test_each_documented_file_resolves_for_its_expert(cache):
    snapshot = _snapshot(cache, REPO, {name: b"\0" for name in ALL_FILES})
    for expert in (hub.GEOMETRY, hub.APPEARANCE):  # the documented default: 2Xplat-L holds both experts
        path, why = resolve_hub(REPO, expert)
        assert path == snapshot / "2xplat_large_dl3dv_lr.pt" and "documented default" in why
        assert resolve_checkpoint(REPO, expert=expert) == [path]
    for name in ALL_FILES:  # REPO:FILENAME picks any file the asking expert can load, and refuses the others
        entry = hub.lookup(REPO, name)
        for expert in (hub.GEOMETRY, hub.APPEARANCE):
            if expert in hub.ROLES[entry.role]:
                assert resolve_hub(f"{REPO}:{name}", expert)[0] == snapshot / name
            else:
                with pytest.raises(BadInputError, match=f"holds no {expert} expert"):
                    resolve_hub(f"{REPO}:{name}", expert)
    with pytest.raises(MissingWeightsError, match="no file nope.pt"):
        resolve_hub(f"{REPO}:nope.pt", hub.GEOMETRY)


def test_preference_order_when_the_default_is_absent(cache):
    snapshot = _snapshot(cache, REPO, {n: b"\0" for n in ("2xplat_dl3dv_lr.pt", "mvp_dl3dv_lr.pt",
                                                           "da3_large.safetensors", "da3_giant.safetensors")})
    assert resolve_hub(REPO, hub.GEOMETRY)[0] == snapshot / "2xplat_dl3dv_lr.pt"  # 2Xplat-G before plain DA3
    assert resolve_hub(REPO, hub.APPEARANCE)[0] == snapshot / "2xplat_dl3dv_lr.pt"  # before MVP's init weights
    (snapshot / "2xplat_dl3dv_lr.pt").unlink()
    assert resolve_hub(REPO, hub.GEOMETRY)[0] == snapshot / "da3_large.safetensors"  # no "several files" refusal
    assert resolve_hub(REPO, hub.APPEARANCE)[0] == snapshot / "mvp_dl3dv_lr.pt"
    (snapshot / "mvp_dl3dv_lr.pt").unlink()
    with pytest.raises(MissingWeightsError, match="none of the appearance expert's published files"):
        resolve_hub(REPO, hub.APPEARANCE)


def test_other_known_and_unknown_repositories(cache):
    da3 = _snapshot(cache, "depth-anything/DA3-LARGE-1.1", {"model.safetensors": b"\0", "config.json": b"{}"})
    assert resolve_hub("depth-anything/DA3-LARGE-1.1", hub.GEOMETRY)[0] == da3 / "model.safetensors"
    assert "CC-BY-NC-4.0" in resolve_hub("depth-anything/DA3-LARGE-1.1", hub.GEOMETRY)[1]
    mvp_repo = _snapshot(cache, "Gynjn/MVP", {"mvp.pt": b"\0"})
    assert resolve_hub("Gynjn/MVP", hub.APPEARANCE)[0] == mvp_repo / "mvp.pt"
    with pytest.raises(MissingWeightsError):
        resolve_hub("Gynjn/MVP", hub.GEOMETRY)
    _snapshot(cache, "someone/else", {"a.safetensors": b"\0", "b.safetensors": b"\0"})
    with pytest.raises(BadInputError, match="several .safetensors"):  # ambiguity refused for unknown repos only
        resolve_hub("someone/else", hub.GEOMETRY)
    with pytest.raises(MissingWeightsError, match="not in the local Hugging Face cache"):
        resolve_hub("someone/missing", hub.GEOMETRY)


def test_auto_picks_2xplat_for_both_experts(cache, tiny_2xplat):
    snapshot = _snapshot(cache, REPO, {"2xplat_large_dl3dv_lr.pt": tiny_2xplat, "mvp_dl3dv_lr.pt": b"\0",
                                       "da3_large.safetensors": b"\0", "da3_giant.safetensors": b"\0"})
    chosen = str(snapshot / "2xplat_large_dl3dv_lr.pt")
    assert poses.choose_expert(poses.PosesConfig()) == ("da3", chosen)
    assert poses.choose_expert(poses.PosesConfig(expert="da3", checkpoint=REPO)) == ("da3", chosen)
    assert splat.resolve_expert(splat.SplatConfig()) == ("mvp", chosen)


def test_without_the_snapshot_auto_falls_back_and_named_experts_refuse(cache):
    assert poses.choose_expert(poses.PosesConfig()) == ("sfm", None)
    assert splat.resolve_expert(splat.SplatConfig()) == ("classical", None)
    with pytest.raises(MissingWeightsError):
        poses.choose_expert(poses.PosesConfig(expert="da3"))
    with pytest.raises(MissingWeightsError):
        poses.choose_expert(poses.PosesConfig(checkpoint=REPO))


def _images(folder: Path) -> Path:
    folder.mkdir()
    for i in range(2):
        Image.new("RGB", (32, 24), (40 * i, 90, 200)).save(folder / f"{i}.png")
    return folder


def test_poses_cli_hub_id_errors_have_their_exit_codes(cache, tmp_path):
    _snapshot(cache, REPO, {"mvp_dl3dv_lr.pt": b"\0"})
    images = _images(tmp_path / "images")
    result = runner.invoke(app, ["poses", str(images), "-o", str(tmp_path / "ws"), "--checkpoint", REPO])
    assert result.exit_code == EXIT_MISSING_WEIGHTS, result.output
    assert "none of the geometry expert's published files" in result.output
    result = runner.invoke(app, ["poses", str(images), "-o", str(tmp_path / "ws"), "--checkpoint",
                                 f"{REPO}:mvp_dl3dv_lr.pt"])
    assert result.exit_code == EXIT_BAD_INPUT, result.output


def test_run_uses_both_2xplat_experts_at_224_and_matches_splat(cache, tiny_2xplat, tmp_path):
    snapshot = _snapshot(cache, REPO, {"2xplat_large_dl3dv_lr.pt": tiny_2xplat, "mvp_dl3dv_lr.pt": b"\0"})
    example = tmp_path / "scene"
    make_example(example, num_views=4, size=64)
    ws = tmp_path / "ws"
    result = runner.invoke(app, ["run", str(example / "images"), "-o", str(ws)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "expert: da3" in text and "appearance expert: mvp" in text, text
    assert text.count("2xplat_large_dl3dv_lr.pt") >= 2 and "documented default" in text
    sidecar = json.loads((ws / "2xplat.json").read_text())
    assert sidecar["poses"]["checkpoint"] == str(snapshot / "2xplat_large_dl3dv_lr.pt")
    backend = sidecar["poses"]["backend"]
    assert backend["network_size"] == [224, 224] and backend["checkpoint_kind"] == "2Xplat geometry expert (pruned)"
    alone = tmp_path / "alone.ply"
    result = runner.invoke(app, ["splat", str(example / "images"), "--poses", str(ws / "sparse" / "0"),
                                 "-o", str(alone)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    a, b = read_ply(ws / "scene.ply"), read_ply(alone)
    assert len(a) == len(b) > 0
    for g in (a, b):  # MVP ran at its own 224, not at any other expert's default
        assert g.metadata["stats"]["resolution"] == [224, 224] and g.metadata["options"]["resolution"] == 224
        assert g.metadata["options"]["checkpoint"] == str(snapshot / "2xplat_large_dl3dv_lr.pt")
    for field in ("means", "log_scales", "quats", "opacity_logits", "sh"):
        assert torch.equal(getattr(a, field), getattr(b, field)), field


def test_the_table_is_in_poses_help():
    assert "2xplat_large_dl3dv_lr.pt (geometry+appearance, large, no licence stated; non-commercial" in hub.table()
    assert "da3_giant.safetensors (geometry, giant, CC-BY-NC-4.0)" in hub.table()
    result = runner.invoke(app, ["poses", "--help"], env={"COLUMNS": "2000"})
    assert result.exit_code == 0 and hub.table() in " ".join(result.output.split())


def test_variant_picks_the_published_file_of_that_variant(cache, tmp_path):
    snapshot = _snapshot(cache, REPO, {name: b"\0" for name in ALL_FILES})
    assert resolve_hub(REPO, hub.GEOMETRY, variant="giant")[0] == snapshot / "2xplat_dl3dv_lr.pt"
    assert resolve_hub(REPO, hub.APPEARANCE, variant="giant")[0] == snapshot / "2xplat_dl3dv_lr.pt"
    assert resolve_hub(REPO, hub.APPEARANCE, variant="mvp-224")[0] == snapshot / "mvp_dl3dv_lr.pt"
    assert resolve_hub(REPO, hub.GEOMETRY, variant="large")[0] == snapshot / "2xplat_large_dl3dv_lr.pt"
    (snapshot / "2xplat_dl3dv_lr.pt").unlink()
    assert resolve_hub(REPO, hub.GEOMETRY, variant="giant")[0] == snapshot / "da3_giant.safetensors"
    with pytest.raises(MissingWeightsError, match="2xplat_dl3dv_lr.pt"):
        resolve_hub(REPO, hub.APPEARANCE, variant="giant")
    with pytest.raises(UsageError, match="--variant small: HwasikJeong/2Xplat publishes"):
        resolve_hub(REPO, hub.GEOMETRY, variant="small")
    with pytest.raises(UsageError, match="--variant large"):  # a named file and a variant: two choices
        resolve_hub(f"{REPO}:mvp_dl3dv_lr.pt", hub.APPEARANCE, variant="large")
    # the pipelines: the default repository, a hub id, and a local path (refused with a variant)
    assert poses.choose_expert(poses.PosesConfig(variant="large"))[1] == str(snapshot / "2xplat_large_dl3dv_lr.pt")
    assert splat.resolve_expert(splat.SplatConfig(variant="mvp-224"))[1] == str(snapshot / "mvp_dl3dv_lr.pt")
    with pytest.raises(UsageError):
        splat.resolve_expert(splat.SplatConfig(checkpoint=str(snapshot / "mvp_dl3dv_lr.pt"), variant="large"))
    images = _images(tmp_path / "images")
    result = runner.invoke(app, ["poses", str(images), "-o", str(tmp_path / "ws"), "--variant", "tiny"])
    assert result.exit_code == EXIT_USAGE and "--variant tiny" in result.output, result.output


def test_variant_without_the_snapshot_is_not_found(cache):
    with pytest.raises(MissingWeightsError):
        poses.choose_expert(poses.PosesConfig(variant="large"))
    with pytest.raises(MissingWeightsError):
        splat.resolve_expert(splat.SplatConfig(variant="large"))


def test_run_passes_variant_to_both_experts(cache, tiny_2xplat, tmp_path):
    _snapshot(cache, REPO, {"2xplat_large_dl3dv_lr.pt": tiny_2xplat})
    images = _images(tmp_path / "images")
    result = runner.invoke(app, ["run", str(images), "-o", str(tmp_path / "ws"), "--variant", "giant"])
    assert result.exit_code == EXIT_MISSING_WEIGHTS and "2xplat_dl3dv_lr.pt" in result.output, result.output
    result = runner.invoke(app, ["run", str(images), "-o", str(tmp_path / "ws"), "--variant", "small"])
    assert result.exit_code == EXIT_USAGE and "--variant small" in result.output, result.output


def test_loaders_given_the_hub_id_read_the_2xplat_file(cache, tiny_2xplat):
    """eval --protocol and finetune load through load_mvp / load_da3 / read_state_dict: a hub id with several files
    reaches the 2Xplat checkpoint there too, instead of refusing the choice."""
    from twoxplat.experts.checkpoints import read_state_dict
    from twoxplat.experts.geometry.da3.load import load_da3
    from twoxplat.experts.appearance.mvp.load import load_mvp

    _snapshot(cache, REPO, {"2xplat_large_dl3dv_lr.pt": tiny_2xplat, "mvp_dl3dv_lr.pt": b"\0",
                            "da3_large.safetensors": b"\0", "da3_giant.safetensors": b"\0"})
    expected = torch.load(tiny_2xplat, weights_only=True)["ema"]
    assert read_state_dict(REPO, expert="appearance").keys() == expected.keys()
    assert load_mvp(REPO).config == MVP_TINY
    geometry, _ = load_da3(REPO)
    tiny = DA3Net("da3-tiny-l", prune=True)
    assert sum(p.numel() for p in geometry.parameters()) == sum(p.numel() for p in tiny.parameters())


def test_the_weights_used_are_printed_and_recorded_with_their_sha256(cache, tiny_2xplat, tmp_path, capsys):
    """Issue 10 §4: every stage that loads weights says which file (variant, licence, parameters, sha256) and
    records it in its summary and provenance record (the .ply metadata; the poses record)."""
    import hashlib

    from twoxplat.io.ply import read_ply

    _snapshot(cache, REPO, {"2xplat_large_dl3dv_lr.pt": tiny_2xplat})
    digest = hashlib.sha256(tiny_2xplat.read_bytes()).hexdigest()
    images = _images(tmp_path / "images")
    ws = tmp_path / "ws"
    result = runner.invoke(app, ["run", str(images), "-o", str(ws), "--json"])
    assert result.exit_code == 0, result.output
    assert f"da3 weights: {cache}" in result.output and f"mvp weights: {cache}" in result.output
    assert f"sha256 {digest[:12]}" in result.output and "parameters" in result.output
    record = read_ply(ws / "scene.ply").metadata["stats"]["weights"]
    assert record["files"][0]["sha256"] == digest and record["files"][0]["variant"] == "large"
    assert "non-commercial in practice" in record["files"][0]["licence"]
    loaded = [line for line in result.output.splitlines() if " weights: " in line]
    assert len(loaded) == 2 and all("non-commercial in practice (built on DA3-LARGE" in line for line in loaded)
    poses_record = json.loads((ws / "2xplat.json").read_text())
    assert digest in json.dumps(poses_record)


@pytest.mark.parametrize("path,licence", [
    ("hub/models--depth-anything--DA3-GIANT/snapshots/abc/model.safetensors", "CC-BY-NC-4.0"),
    ("hub/models--depth-anything--DA3-BASE/snapshots/abc/model.safetensors", "Apache-2.0"),
    ("hub/models--depth-anything--DA3-LARGE-1.1/snapshots/abc/model.safetensors",
     "CC-BY-NC-4.0 (DA3 README; the hub card says Apache-2.0)"),
    ("anywhere/2xplat_dl3dv_lr.pt", "no licence stated; non-commercial in practice (built on DA3-GIANT-1.1, "
                                    "CC BY-NC 4.0)"),
    ("anywhere/mvp.pt", "licence not stated"),
    ("anywhere/model.safetensors", None),  # every DA3 repository names its file alike: no guess
    ("hub/models--someone--else/snapshots/abc/model.safetensors", None),
])
def test_a_weight_file_is_identified_by_its_repository_not_its_bare_name(path, licence):
    entry = hub.identify(path)
    assert (entry.licence if entry else None) == licence


@pytest.mark.parametrize("command", ["poses", "splat", "run"])
def test_help_names_a_commercially_usable_choice(command):
    result = runner.invoke(app, [command, "--help"], terminal_width=400)
    assert result.exit_code == 0 and hub.COMMERCIAL_CHOICE in " ".join(result.output.split())
