"""Joint training on CPU with a seeded tiny model on the synthetic scene (no shared data needed): the loss goes
down, resuming is bit-for-bit, checkpoints load in the inference loaders, and the optimiser, schedule, EMA and
NaN-skip details."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.errors import EXIT_MISSING_WEIGHTS, EXIT_OUTPUT_EXISTS, OutputExistsError, UsageError
from twoxplat.experts.geometry.da3.load import load_da3
from twoxplat.experts.appearance.mvp.model import MVP_TINY
from twoxplat.experts.appearance.mvp.load import load_mvp
from twoxplat.pipeline import finetune
from twoxplat.synthetic import generate, write_example
from twoxplat.training import data as D
from twoxplat.training.model import build_model, tiny_model
from twoxplat.training.trainer import (
    Parallel,
    TrainConfig,
    Trainer,
    cosine_schedule,
    objective,
    parameter_groups,
)

SIZE = 32
TINY = dict(resolution=SIZE, views="2", targets="2", batch="1", window="2-5", perceptual_weight=0.0, seed=3)


def write_tiny_checkpoint(path: Path) -> str:
    save_file(tiny_model(0).state_dict(), path)
    return str(path)


def write_synthetic_scene(folder: Path) -> Path:
    """A 10-view COLMAP workspace of the project's analytic test scene (48x36 images, exact cameras)."""
    write_example(generate(num_views=10, size=48, supersample=1, num_points=200), folder)
    return folder


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    return write_tiny_checkpoint(tmp_path_factory.mktemp("weights") / "tiny.safetensors")


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    return write_synthetic_scene(tmp_path_factory.mktemp("data") / "scene")


@pytest.fixture(scope="module")
def scene_batch(scene_dir):
    (scene,) = D.find_scenes(scene_dir, "colmap")
    return D.collate([D.load_sample(scene, [0, 4], [1, 3], SIZE)])


def _loss(model, batch, config):
    with torch.no_grad():
        return float(objective(model(batch), batch, config, None, torch.Generator().manual_seed(0))["total"])


def test_a_few_steps_lower_the_loss(tiny_weights, scene_batch, tmp_path):
    model, sources = build_model(init=tiny_weights)
    assert sources["geometry"] == tiny_weights
    config = TrainConfig(steps=10, lr=1e-4, perceptual_weight=0.0, save_every=0)
    before = _loss(model, scene_batch, config)
    trainer = Trainer(model, lambda step: scene_batch, config, tmp_path, Parallel())
    summary = trainer.fit()
    after = _loss(model, scene_batch, config)
    assert summary["optimizer_steps"] == 10 and after < 0.6 * before, (before, after)
    lines = (tmp_path / "log.csv").read_text().splitlines()
    assert lines[0].startswith("step,loss,mse") and len(lines) == 11


def test_resume_continues_bit_for_bit(tiny_weights, scene_dir, tmp_path):
    run = tmp_path / "run"
    options = dict(TINY, init=tiny_weights, steps=3, save_every=1, lr=1e-3)
    finetune.main(scene_dir, run, finetune.FinetuneConfig(**options))
    ckpts = sorted((run / "checkpoints").glob("ckpt_*.pt"))
    assert [p.name for p in ckpts] == [f"ckpt_{s:016d}.pt" for s in (1, 2, 3)]
    reference = torch.load(ckpts[-1], weights_only=True)
    log = (run / "log.jsonl").read_text()
    with pytest.raises(OutputExistsError):
        finetune.main(scene_dir, run, finetune.FinetuneConfig(**options))

    for p in ckpts[1:]:
        p.unlink()
    finetune.main(scene_dir, run, finetune.FinetuneConfig(**options, resume=True))
    resumed = torch.load(run / "checkpoints" / ckpts[-1].name, weights_only=True)
    assert resumed["fwdbwd_pass_step"] == 3 and resumed["param_update_step"] == 3
    for part in ("model", "ema"):
        assert all(torch.equal(resumed[part][k], reference[part][k]) for k in reference[part]), part
    ref_opt, got_opt = reference["optimizer"]["state"], resumed["optimizer"]["state"]
    assert all(torch.equal(got_opt[i]["exp_avg"], ref_opt[i]["exp_avg"]) for i in ref_opt)

    def rows(text):
        return [{k: v for k, v in json.loads(ln).items() if k != "seconds"} for ln in text.splitlines()]

    assert rows((run / "log.jsonl").read_text()) == rows(log)

    # The checkpoint folder loads in the inference loaders (its EMA weights).
    geometry, report = load_da3(run / "checkpoints")
    assert report.ok and geometry.cfg.embed_dim == 64
    appearance = load_mvp(str(run / "checkpoints"))
    key = "stage1.0.attn.to_qkv.weight"
    assert torch.equal(appearance.state_dict()[key], resumed["ema"][key])


def test_presets_and_weight_sources():
    paper = finetune._resolve_preset(finetune.FinetuneConfig(preset="paper"))
    code = finetune._resolve_preset(finetune.FinetuneConfig())
    assert (paper.perceptual_weight, paper.beta2) == (0.5, 0.99) and (code.perceptual_weight, code.beta2) == (0.2, 0.95)
    explicit = finetune._resolve_preset(finetune.FinetuneConfig(preset="paper", perceptual_weight=0.0))
    assert explicit.perceptual_weight == 0.0 and explicit.beta2 == 0.99
    with pytest.raises(UsageError, match="--from-scratch"):
        build_model()
    model, sources = build_model(from_scratch=True, geometry_preset="da3-tiny-l", appearance_config=MVP_TINY)
    assert sources == {"geometry": "random init", "appearance": "random init"}
    assert model.pose_regressor.cfg.ffn == "mlp" and model.training


def test_optimizer_details(tiny_weights):
    model, _ = build_model(init=tiny_weights)
    decay, no_decay = parameter_groups(model, 0.05)
    assert decay["weight_decay"] == 0.05 and no_decay["weight_decay"] == 0.0
    assert all(p.ndim >= 2 for p in decay["params"]) and all(p.ndim <= 1 for p in no_decay["params"])
    f = cosine_schedule(0, 100)
    assert f(0) == 1.0 and abs(f(50) - 0.5) < 1e-12 and f(100) == 0.0
    w = cosine_schedule(10, 110)
    assert w(5) == 0.5 and w(10) == 1.0


def test_ema_and_nan_skip(tiny_weights, scene_batch, tmp_path):
    model, _ = build_model(init=tiny_weights)
    nan_images = torch.full((4, 3, SIZE, SIZE), math.nan)
    bad = D.collate([D.Sample("nan", nan_images, scene_batch.context_c2w[0].repeat(2, 1, 1),
                              scene_batch.context_fxfycxcy[0].repeat(2, 1), torch.arange(4), 2)])
    batches = {0: scene_batch, 1: bad}
    config = TrainConfig(steps=2, lr=1e-3, ema_decay=0.5, perceptual_weight=0.0, save_every=0,
                         activation_checkpointing=False)
    trainer = Trainer(model, batches.__getitem__, config, tmp_path, Parallel())
    start = {k: v.clone() for k, v in model.state_dict().items()}
    first = trainer.train_step()
    after_one = {k: v.clone() for k, v in model.state_dict().items()}
    key = "stage1.0.mlp.c_fc.weight"
    assert first["skipped"] == 0 and not torch.equal(after_one[key], start[key])
    assert torch.allclose(trainer.ema[key], 0.5 * start[key] + 0.5 * after_one[key])
    second = trainer.train_step()
    assert second["skipped"] == 1 and trainer.updates == 1
    assert all(torch.equal(model.state_dict()[k], after_one[k]) for k in after_one)


def test_cli_refuses_the_perceptual_loss_without_vgg_weights(tiny_weights, scene_dir, tmp_path):
    runner = CliRunner()
    args = ["finetune", str(scene_dir), "-o", str(tmp_path / "run"), "--init", tiny_weights, "--steps", "1"]
    result = runner.invoke(app, args)
    assert result.exit_code == EXIT_MISSING_WEIGHTS and "--perceptual-weight 0" in result.output
    assert not (tmp_path / "run").exists()
    help_text = runner.invoke(app, ["finetune", "--help"], env={"COLUMNS": "250"}).output
    for flag in ("--from-scratch", "--resume", "--preset", "--vgg-weights", "--activation-checkpointing"):
        assert flag in help_text


def test_cli_refuses_to_mix_runs(tmp_path, scene_dir):
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "ckpt_0000000000000001.pt").write_bytes(b"")
    result = CliRunner().invoke(app, ["finetune", str(scene_dir), "-o", str(tmp_path / "run"),
                                      "--from-scratch", "--perceptual-weight", "0"])
    assert result.exit_code == EXIT_OUTPUT_EXISTS
