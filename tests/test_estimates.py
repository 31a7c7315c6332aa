"""Cost estimates of the learned experts: FLOP counts (exact), the per-machine rate behind the time estimate, and
the memory estimates against a peak measured in a fresh process."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from twoxplat import runtime
from twoxplat.experts.appearance.mvp import cost as mvp_cost
from twoxplat.experts.appearance.mvp import model as mvp
from twoxplat.experts.geometry.da3 import cost as da3_cost
from twoxplat.experts.geometry.da3 import model as da3

REPO = Path(__file__).resolve().parents[1]


def _counted(fn) -> int:
    """FLOPs that torch's counter sees; the math attention kernel, since the fused CPU one is not in its table."""
    with FlopCounterMode(display=False) as counter, torch.inference_mode(), sdpa_kernel(SDPBackend.MATH):
        fn()
    return counter.get_total_flops()


@pytest.mark.parametrize("preset,with_head", [("da3-tiny-l", False), ("da3-tiny-g", False), ("da3-tiny-full", True)])
@pytest.mark.parametrize("views,height,width", [(1, 42, 56), (2, 28, 28), (5, 42, 70)])
def test_da3_flops_are_exactly_what_the_forward_does(preset, with_head, views, height, width):
    torch.manual_seed(0)
    net = da3.DepthAnything3(preset, prune=not with_head, ref_view_strategy="saddle_balanced")
    images = torch.rand(1, views, 3, height, width)
    expected = da3_cost.estimate_flops(preset, views, height, width, with_head=with_head,
                                  ref_view_strategy="saddle_balanced")
    assert expected == _counted(lambda: net(images))


@pytest.mark.parametrize("views,height,width", [(2, 32, 48), (4, 32, 32), (6, 48, 32)])
def test_mvp_flops_are_exactly_what_the_forward_does(views, height, width):
    torch.manual_seed(0)
    model = mvp.MVP(mvp.MVP_TINY)
    c2w = torch.eye(4).repeat(1, views, 1, 1)
    c2w[0, :, 0, 3] = torch.arange(views) * 0.1
    f = torch.tensor([40.0, 40.0, width / 2, height / 2]).repeat(1, views, 1)
    images = torch.rand(1, views, 3, height, width)
    assert mvp_cost.estimate_flops(mvp.MVP_TINY, views, height, width) == _counted(lambda: model(images, c2w, f))


def test_flops_grow_with_views_and_resolution():
    base = da3_cost.estimate_flops("da3-large", 4, 224, 224)
    assert da3_cost.estimate_flops("da3-large", 8, 224, 224) > 2 * base  # global attention is quadratic in views
    assert da3_cost.estimate_flops("da3-large", 4, 448, 448) > 4 * base
    assert mvp_cost.estimate_flops(mvp.MVP_2XPLAT, 12, 224, 224) > 2 * mvp_cost.estimate_flops(mvp.MVP_2XPLAT, 6, 224, 224)


# ------------------------------------------------------------------------------------------- time estimate
@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return tmp_path / "cache" / "twoxplat" / runtime.THROUGHPUT_CACHE


def test_the_matmul_rate_is_measured_once_per_machine(cache, monkeypatch):
    cpu = torch.device("cpu")
    rate = runtime.matmul_rate(cpu)
    assert rate > 0 and cache.is_file()
    key = f"matmul | {runtime.machine_key(cpu, None)}"
    assert json.loads(cache.read_text())[key] == rate
    monkeypatch.setattr(torch, "rand", lambda *a, **k: pytest.fail("measured again"))
    assert runtime.matmul_rate(cpu) == rate


def test_bf16_has_its_own_rate(cache):
    cpu = torch.device("cpu")
    assert runtime.machine_key(cpu, None) != runtime.machine_key(cpu, torch.bfloat16)
    assert "bf16" in runtime.machine_key(cpu, torch.bfloat16) and runtime.matmul_rate(cpu, torch.bfloat16) > 0


def test_expected_time_learns_the_rate_of_a_timed_run(cache):
    cpu = torch.device("cpu")
    seconds, basis = runtime.expected_seconds("da3 da3-large", 10**12, cpu)
    assert "matmul rate" in basis
    assert seconds == pytest.approx(1e12 / (runtime.matmul_rate(cpu) * runtime.DEFAULT_EFFICIENCY))
    runtime.record_rate("da3 da3-large", 10**12, 0.5, cpu)  # too short to say anything: not kept
    assert "matmul rate" in runtime.expected_seconds("da3 da3-large", 10**12, cpu)[1]
    runtime.record_rate("da3 da3-large", 10**12, 20.0, cpu)
    seconds, basis = runtime.expected_seconds("da3 da3-large", 3 * 10**12, cpu)
    assert seconds == pytest.approx(60.0) and "last run" in basis
    assert "matmul rate" in runtime.expected_seconds("da3 da3-small", 10**12, cpu)[1]  # per network size
    assert "matmul rate" in runtime.expected_seconds("da3 da3-large", 10**12, cpu, torch.bfloat16)[1]


def test_an_unusable_cache_only_costs_a_measurement(tmp_path, monkeypatch):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocked))  # the cache folder cannot be created
    assert runtime.matmul_rate(torch.device("cpu")) > 0
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    (tmp_path / "cache" / "twoxplat").mkdir(parents=True)
    (tmp_path / "cache" / "twoxplat" / runtime.THROUGHPUT_CACHE).write_text("[1, 2")  # corrupt
    assert runtime.expected_seconds("mvp x", 10**9, torch.device("cpu"))[0] > 0


def test_timed_forward_logs_the_estimate_first_and_records_the_rate(cache, capsys, monkeypatch):
    cpu = torch.device("cpu")
    runtime.matmul_rate(cpu)  # measured (and cached) before the clock below is faked
    clock = iter([100.0, 104.0])
    monkeypatch.setattr(runtime.time, "perf_counter", lambda: next(clock))
    with runtime.timed_forward("mvp 256/512/1024/p4", 8 * 10**12, cpu):
        assert "mvp: 8 TFLOP, expected to take about" in capsys.readouterr().err
    assert runtime.expected_seconds("mvp 256/512/1024/p4", 10**12, cpu)[0] == pytest.approx(0.5)


@pytest.mark.parametrize("seconds,text", [(0.25, "0.25 s"), (42.4, "42 s"), (200, "3 min 20 s"),
                                          (3900, "1 h 05 min")])
def test_format_duration(seconds, text):
    assert runtime.format_duration(seconds) == text


# ------------------------------------------------------------------------------------------ memory estimate
ALLOCATOR_NOISE_BYTES = 32 * 2**20  # far below what decides whether a run fits
def _measured_da3(preset: str, views: int, height: int, width: int) -> dict:
    """One row of ``benchmarks/poses.py``'s learned part: the peak-RSS delta of the forward in a fresh process."""
    cmd = [sys.executable, str(REPO / "benchmarks" / "poses.py"), "--measure-learned", preset, str(views), "0",
           str(height), str(width)]
    out = subprocess.run(cmd, check=True, cwd=REPO, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.parametrize("preset,views,height,width", [
    ("da3-tiny-l", 4, 56, 56),  # tiny: the fixed per-pass overhead is most of it
    ("da3-small", 6, 168, 224),  # medium: the activations dominate
])
def test_da3_memory_estimate_is_within_a_factor_of_the_measured_peak(preset, views, height, width):
    """Activations (estimate minus weights) against the peak-RSS delta of the forward, within a factor 1.5 either
    way (too high refuses runs that fit, too low lets through runs that do not), or within the allocator's noise:
    the tiny case's delta has measured anywhere from 16 to 40 MB for the same forward, depending on what the
    process's heap held before."""
    row = _measured_da3(preset, views, height, width)
    measured, estimate = row["peak_rss_delta_bytes"], row["estimated_activation_bytes"]
    within_factor = measured / 1.5 <= estimate <= 1.5 * measured
    assert within_factor or abs(estimate - measured) <= ALLOCATOR_NOISE_BYTES, (measured, estimate)


@pytest.mark.parametrize("preset,views,size", [("tiny", 2, 32), ("2xplat", 2, 112)])
def test_mvp_memory_estimate_is_within_a_factor_of_the_measured_peak(preset, views, size):
    """The whole process's peak RSS (weights and runtime included, as the estimate is), within a factor 1.5."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        import splat as splat_benchmark
    finally:
        sys.path.pop(0)
    row = splat_benchmark.mvp_worker(views, "fp32", size, preset)
    measured, estimate = row["peak_rss_bytes"], row["estimate_bytes"]
    assert measured / 1.5 <= estimate <= 1.5 * measured, (measured, estimate)
