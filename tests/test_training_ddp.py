"""Data parallelism: under ``torchrun --nproc_per_node 2`` (gloo, CPU) the DistributedDataParallel model averages
the same gradients as one process that sees the whole batch. This file is also the worker script that torchrun runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
SIZE = 32


def _batch_and_model(scene_dir: Path, weights: str):
    from twoxplat import console
    from twoxplat.training import data as D
    from twoxplat.training.model import build_model

    console.set_quiet(True)
    (scene,) = D.find_scenes(scene_dir, "colmap")
    batch = D.collate([D.load_sample(scene, [0, 4], [2], SIZE), D.load_sample(scene, [6, 9], [7], SIZE)])
    torch.manual_seed(0)
    model, _ = build_model(init=weights)
    return batch, model


def _gradients(model, batch, par) -> dict[str, torch.Tensor]:
    from twoxplat.training.trainer import TrainConfig, data_parallel, objective

    config = TrainConfig(perceptual_weight=0.0, opacity_weight=0.0)  # the regulariser's directions are per rank
    network = data_parallel(model, par)
    assert isinstance(network, torch.nn.parallel.DistributedDataParallel) == (par.world_size > 1)
    terms = objective(network(batch), batch, config, None, torch.Generator().manual_seed(0))
    terms["total"].backward()
    return {n: (p.grad if p.grad is not None else torch.zeros_like(p)).clone() for n, p in model.named_parameters()}


def _worker(scene_dir: str, weights: str, out: str) -> None:
    from twoxplat.training.trainer import init_parallel

    par = init_parallel(torch.device("cpu"))
    assert par.world_size == 2
    batch, model = _batch_and_model(Path(scene_dir), weights)
    grads = _gradients(model, batch.select(slice(par.rank, par.rank + 1)), par)
    if par.main:
        torch.save(grads, out)
    torch.distributed.destroy_process_group()


def _tiny_weights_and_scene(tmp_path: Path) -> tuple[str, Path]:
    """A tiny two-expert checkpoint and a 10-view synthetic COLMAP scene."""
    from safetensors.torch import save_file

    from twoxplat.synthetic import generate, write_example
    from twoxplat.training.model import tiny_model

    weights = str(tmp_path / "tiny.safetensors")
    save_file(tiny_model(0).state_dict(), weights)
    scene_dir = tmp_path / "scene"
    write_example(generate(num_views=10, size=48, supersample=1, num_points=200), scene_dir)
    return weights, scene_dir


def _torchrun(*args: str) -> None:
    """``torchrun --standalone --nproc_per_node 2 ARGS`` with one thread per rank; fails the test on error."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", *args]
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]


def test_two_processes_average_the_single_process_gradients(tmp_path):
    weights, scene_dir = _tiny_weights_and_scene(tmp_path)
    out = tmp_path / "grads.pt"
    _torchrun(str(Path(__file__).resolve()), str(scene_dir), weights, str(out))

    from twoxplat.training.trainer import Parallel

    batch, model = _batch_and_model(scene_dir, weights)
    single = _gradients(model, batch, Parallel())
    parallel = torch.load(out, weights_only=True)
    assert set(parallel) == set(single)
    total = torch.cat([g.reshape(-1) for g in single.values()])
    assert total.abs().max() > 0
    for name, g in single.items():
        # Summation order differs (per-rank batches, one thread per rank). Some gradients are exactly zero in
        # theory (e.g. cam_dec.fc_t.bias: a common shift of all predicted cameras is normalised away) and are
        # rounding noise (~1e-6), hence the floor relative to the largest gradient.
        assert (parallel[name] - g).abs().max() <= 1e-3 * g.abs().max() + 1e-5 * total.abs().max(), name


def test_finetune_command_under_torchrun(tmp_path):
    """``torchrun --nproc_per_node 2 -m twoxplat finetune``: both ranks train, rank 0 writes the run folder."""
    weights, scene_dir = _tiny_weights_and_scene(tmp_path)
    run = tmp_path / "run"
    _torchrun("-m", "twoxplat", "finetune", str(scene_dir), "-o", str(run), "--init", weights, "--steps", "2",
              "--resolution", str(SIZE), "--views", "2", "--targets", "2", "--batch", "1", "--window", "2-5",
              "--perceptual-weight", "0", "--device", "cpu", "--quiet")
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2] and all(r["batch"] == 2 for r in log)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["ckpt_0000000000000002.pt"]


if __name__ == "__main__":
    _worker(*sys.argv[1:4])
