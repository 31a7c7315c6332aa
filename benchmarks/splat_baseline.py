"""The classical appearance expert against a plain 3DGS-style optimisation, same scene, same process, same budgets.

The fair comparison on a shared machine: both methods run in this one process, alternating (classical, then
baseline, for each budget), so that both see about the same load. Protocol as in ``benchmarks/splat.py`` (LLFF:
every 8th image held out, the rest are the context views, ``--resolution`` long side, white background, held-out
PSNR at the ground-truth cameras).

Baseline ("plain 3DGS"): one Gaussian per SfM point of the model's ``sparse/0`` (COLMAP colour, isotropic std =
mean distance to the 3 nearest points, opacity 0.1, SH degree 0), Adam with the 3DGS learning rates, the same loss
as the classical expert (``0.8·L1 + 0.2·(1 − SSIM 7×7 box)``), one view per step, the first half of the budget at
half the working resolution (the classical fit's coarse-to-fine schedule), and simple densification (the
optimizer's own :func:`~twoxplat.experts.refinement.optimize.densify`): every ``--densify-every`` steps during the first 60 % of the budget, Gaussians whose mean
screen-space gradient exceeds 2e-4 (NDC units, as 3DGS) are cloned (small) or split in two (larger than 1 % of the
scene extent), and Gaussians below opacity 0.005 are pruned.

Both methods' budgets are wall seconds of optimisation (for the classical expert a cap on its fixed schedule of
:data:`~twoxplat.experts.refinement.optimize.CLASSICAL_STEPS` steps, so a budget longer than the schedule leaves it finished early); the
classical expert's MVS and initialisation come on top and are listed separately (``pre_s``).

Both are scored on the held-out views at the stored resolution (what ``render`` writes) and at 256 px, beside two
reference rows per scene: the mean colour of the context views (the floor) and the classical MVS start without
optimisation. Each row records steps, Gaussians, peak RSS and the load average before and after.

    python benchmarks/splat_baseline.py                        # budget 60 s on ../shared/data/fern
    python benchmarks/splat_baseline.py --budgets 30 60 180 --scenes ../shared/data/{fern,lego,fox}
    python benchmarks/scenes.py --out /tmp/scenes && python benchmarks/splat_baseline.py --scenes /tmp/scenes/* \
        --output benchmarks/results/splat_baseline_unseen.json    # harder scenes nobody tuned on

Writes ``benchmarks/results/splat_baseline.json``.
"""

from __future__ import annotations

import twoxplat  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch loads OpenMP)

import argparse
import json
import math
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from twoxplat import console
from twoxplat.cameras import Cameras, camera_centers, scale_intrinsics
from twoxplat.experts.appearance.classical import ClassicalConfig, classical_gaussians
from twoxplat.gaussians import SH_C0, Gaussians
from twoxplat.io.colmap import read_model
from twoxplat.io.preprocess import load_views
from twoxplat.experts.refinement.optimize import CLASSICAL, box_ssim, camera_extent, densify, screen_gradient
from twoxplat.experts.appearance.classical.run import DEFAULT_RESOLUTION
from twoxplat.metrics.image import psnr
from twoxplat.pipeline.splat import heldout_psnr, working_size
from twoxplat.render.scene import MODE_KEY
from twoxplat.runtime import peak_rss, reset_peak_rss
from twoxplat.render import rasterization

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "splat_baseline.json"
DEFAULT_SCENE = REPO.parent / "shared" / "data" / "fern"
BACKGROUND = (1.0, 1.0, 1.0)


def context_views(scene: Path, resolution: int) -> tuple[torch.Tensor, Cameras, np.ndarray, np.ndarray]:
    """Context images ``[V, 3, H, W]``, their cameras at the working size, and the SfM points / colours."""
    split = json.loads((scene / "split.json").read_text())
    model = read_model(scene / "sparse" / "0")
    cams = model.cameras.select_names(split["train"])
    h, w = working_size(int(cams.height.max()), int(cams.width.max()), resolution)
    views = load_views(scene / "images", cams, (h, w), square_crop=False)
    h, w = views.images.shape[-2:]
    n = len(cams)
    work = Cameras(cams.names, cams.w2c, views.K, torch.full((n,), w), torch.full((n,), h))
    return views.images.float(), work, model.points, model.colors


def sfm_gaussians(points: np.ndarray, colors: np.ndarray, cameras: Cameras, seed: int,
                  random_points: int = 50_000) -> Gaussians:
    """3DGS initialisation: a Gaussian per point ``[P, 3]`` with colour ``[P, 3]`` uint8; for a model without points
    (a synthetic scene), 3DGS's random start: ``random_points`` grey points uniform in a cube around the world
    origin whose half side is a third of the cameras' median distance from it."""
    if len(points) == 0:
        g = torch.Generator().manual_seed(seed)
        half = float(camera_centers(cameras.w2c).norm(dim=-1).median()) / 3
        points = ((torch.rand(random_points, 3, generator=g, dtype=torch.float64) * 2 - 1) * half).numpy()
        colors = np.full((random_points, 3), 128, dtype=np.uint8)
    means = torch.from_numpy(points).float()
    d2 = torch.cat([torch.cdist(chunk, means).topk(4, largest=False).values[:, 1:] ** 2
                    for chunk in means.split(2048)])
    std = d2.mean(-1).clamp_min(1e-10).sqrt()
    n = len(means)
    rgb = torch.from_numpy(colors).float() / 255
    return Gaussians(
        means=means, quats=torch.tensor([1.0, 0, 0, 0]).repeat(n, 1), log_scales=std.log()[:, None].repeat(1, 3),
        opacity_logits=torch.full((n,), math.log(0.1 / 0.9)), sh=((rgb - 0.5) / SH_C0)[:, None, :],
    )


def plain_3dgs(gaussians: Gaussians, images: torch.Tensor, cameras: Cameras, budget_s: float, seed: int,
               densify_every: int = 100) -> tuple[Gaussians, dict]:
    """Plain 3DGS-style optimisation of ``gaussians`` against ``images`` ``[V, 3, H, W]`` for ``budget_s`` seconds."""
    extent = camera_extent(cameras)
    names = ("means", "quats", "log_scales", "opacity_logits", "sh")
    lrs = {"means": 1.6e-4 * extent, "quats": 1e-3, "log_scales": 5e-3, "opacity_logits": 5e-2, "sh": 2.5e-3}
    params = {k: getattr(gaussians, k).detach().float().clone().requires_grad_(True) for k in names}
    optimizer = torch.optim.Adam([{"params": [params[k]], "lr": lrs[k], "name": k} for k in names], eps=1e-15)
    densify_config = replace(CLASSICAL, densify_grad=2e-4, prune_opacity=0.005, densify_max=10**9)
    viewmats = cameras.w2c.float()
    # The classical fit's coarse-to-fine schedule, allowed to the baseline too: the first half at half resolution.
    half = torch.nn.functional.avg_pool2d(images, 2)
    levels = [(half, scale_intrinsics(cameras.K, half.shape[-1] / images.shape[-1], half.shape[-2] / images.shape[-2]
                                      ).float()), (images, cameras.K.float())]
    bg = torch.tensor([BACKGROUND])
    generator = torch.Generator().manual_seed(seed)
    grad_sum = torch.zeros(len(gaussians))
    seen = torch.zeros(len(gaussians))
    order: list[int] = []
    step = densified = 0
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the classical optimiser: small tensors, shared cores
    first = start = time.perf_counter()
    try:
        while (progress := (time.perf_counter() - start) / budget_s) < 1.0:
            for group in optimizer.param_groups:
                if group["name"] == "means":
                    group["lr"] = lrs["means"] * 0.01**progress
            if not order:
                order = torch.randperm(len(cameras), generator=generator).tolist()
            v = order.pop()
            targets, Ks = levels[0] if progress < 0.5 else levels[1]
            H, W = targets.shape[-2:]
            colors, _, meta = rasterization(
                params["means"], torch.nn.functional.normalize(params["quats"], dim=-1),
                params["log_scales"].exp(), torch.sigmoid(params["opacity_logits"]), params["sh"],
                viewmats[v:v + 1], Ks[v:v + 1], W, H, sh_degree=0, backgrounds=bg, render_mode="RGB",
                backend="cpu",
            )
            meta["means2d"].retain_grad()
            pred = colors[0].permute(2, 0, 1)
            loss = 0.8 * (pred - targets[v]).abs().mean() + 0.2 * (1 - box_ssim(pred, targets[v]))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            norm, visible = screen_gradient(meta)
            grad_sum += norm
            seen += visible
            step += 1
            if step == 1:
                start = time.perf_counter()
            if step % densify_every == 0 and progress < 0.6:
                _, params, optimizer = densify(params, optimizer, lrs, grad_sum / seen.clamp_min(1),
                                               "opacity_logits", extent, densify_config, generator)
                grad_sum = torch.zeros(len(params["means"]))
                seen = torch.zeros(len(params["means"]))
                densified += 1
    finally:
        torch.set_num_threads(threads)
    result = Gaussians(**{k: p.detach() for k, p in params.items()})
    return result, {"iterations": step, "seconds": time.perf_counter() - first, "densifications": densified}


def classical_run(images, cameras, points, budget_s: float | None, seed: int, optimise: bool = True
                  ) -> tuple[Gaussians, dict]:
    """The classical expert with its defaults (``budget_s`` caps its schedule; ``optimise=False``: the MVS start)."""
    config = ClassicalConfig(optimise=optimise, optimizer=replace(CLASSICAL, budget_s=budget_s, background=BACKGROUND))
    start = time.perf_counter()
    g, stats = classical_gaussians(images, cameras, torch.from_numpy(points), config,
                                   torch.Generator().manual_seed(seed))
    g.metadata = {MODE_KEY: CLASSICAL.rasterize_mode}  # scored as the splat stage would write it
    total = time.perf_counter() - start
    opt = stats.get("optimise", {"steps_done": 0, "seconds": 0.0})
    return g, {"iterations": opt["steps_done"], "seconds": opt["seconds"], "pre_s": total - opt["seconds"],
               "initial_gaussians": stats["initial_gaussians"]}


def mean_color_psnr(images: torch.Tensor, scene: Path, test: Cameras, resolution: int) -> float:
    """The floor: every held-out view rendered as the mean colour of the context views."""
    h, w = working_size(int(test.height.max()), int(test.width.max()), resolution)
    gt = load_views(scene / "images", test, (h, w), square_crop=False).images
    return float(psnr(images.mean(dim=(0, 2, 3))[None, :, None, None].expand_as(gt), gt).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=Path, nargs="+", default=[DEFAULT_SCENE])
    parser.add_argument("--budgets", type=float, nargs="+", default=[60.0])
    parser.add_argument("--resolution", type=int, default=DEFAULT_RESOLUTION,
                        help="working long side of both methods (the images' own when smaller)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--densify-every", type=int, default=100)
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    for scene in args.scenes:
        if not (scene / "split.json").is_file():
            raise SystemExit(f"{scene}: not a test scene (needs images/, sparse/0 and split.json)")
    console.set_quiet(True)
    torch.manual_seed(args.seed)
    rows = []
    for scene in args.scenes:
        images, cameras, points, colors = context_views(scene, args.resolution)
        split = json.loads((scene / "split.json").read_text())
        test = read_model(scene / "sparse" / "0").cameras.select_names(split["test"])
        stored = int(max(test.width.max(), test.height.max()))
        runs = [("mean colour", None), ("mvs only", None)]
        runs += [(method, budget) for budget in args.budgets for method in ("classical", "plain_3dgs")]
        for method, budget in runs:
            load_before = os.getloadavg()[0]
            reset_peak_rss()
            if method == "mean colour":
                g, stats = None, {"iterations": 0, "seconds": 0.0}
            elif method == "mvs only":
                g, stats = classical_run(images, cameras, points, None, args.seed, optimise=False)
            elif method == "classical":
                g, stats = classical_run(images, cameras, points, budget, args.seed)
            else:
                start = sfm_gaussians(points, colors, cameras, args.seed)
                g, stats = plain_3dgs(start, images, cameras, budget, args.seed, args.densify_every)
            scores = {}
            for label, res in (("stored", stored), ("256", 256)):
                values = ([mean_color_psnr(images, scene, test, res)] if g is None
                          else heldout_psnr(g, scene / "images", test, res, BACKGROUND))
                scores[label] = float(np.mean(values))
            rows.append({
                "scene": scene.name, "method": method, "budget_s": budget, "psnr_stored": scores["stored"],
                "psnr_256": scores["256"], "steps": stats["iterations"], "optimise_s": stats["seconds"],
                "pre_s": stats.get("pre_s", 0.0), "gaussians": 0 if g is None else len(g),
                "peak_rss_gib": peak_rss() / 2**30, "load_before": load_before, "load_after": os.getloadavg()[0],
                "working_size": [int(cameras.width[0]), int(cameras.height[0])],
            })
            r = rows[-1]
            print(f"{scene.name} {method:<11} budget {budget or 0:>4g} s: PSNR {r['psnr_stored']:.2f} dB stored, "
                  f"{r['psnr_256']:.2f} dB at 256, {r['steps']} steps, {r['gaussians']} Gaussians, load "
                  f"{load_before:.1f}->{r['load_after']:.1f}", flush=True)
    header = (f"{'scene':<11}{'method':<12}{'budget s':>9}{'PSNR dB':>9}{'@256':>7}{'steps':>7}{'s/step':>8}"
              f"{'Gaussians':>11}{'pre s':>7}{'RSS GiB':>8}{'load':>11}")
    print(header)
    for r in rows:
        print(f"{r['scene']:<11}{r['method']:<12}{r['budget_s'] or 0:>9g}{r['psnr_stored']:>9.2f}{r['psnr_256']:>7.2f}"
              f"{r['steps']:>7}{r['optimise_s'] / max(r['steps'], 1):>8.3f}{r['gaussians']:>11}{r['pre_s']:>7.1f}"
              f"{r['peak_rss_gib']:>8.2f}{r['load_before']:>5.1f}->{r['load_after']:<4.1f}")
    info = {"python": platform.python_version(), "torch": torch.__version__, "cpus": os.cpu_count(),
            "machine": platform.machine(), "resolution": args.resolution}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps({"info": info, "rows": rows}, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
