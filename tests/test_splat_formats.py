"""Web formats for Gaussians (``twoxplat/io/splat_formats.py``, ``2xplat convert``): round trips within each format's
quantisation, an independent reader (PlayCanvas ``splat-transform``), bad files, NaN/Inf, overwrite, determinism.

Tolerances, per field, derived from each format's quantisation (the docstrings of the encoders give the layouts):

=================  ==============================  ===================  ==================================
field              SPZ v3                          .splat               compressed PLY
=================  ==============================  ===================  ==================================
position           half of 2^-12                   0 (float32)          half a step of 11/10/11 bits over
                                                                        the chunk range (≤ the scene's)
log scale          half of 1/16                    float32 exp/log      as position, over the scale range
rotation           smallest three, 9-bit: 0.003    8-bit: 0.01          smallest three, 10-bit: 0.003
  (max |Δ| of a component, sign-invariant; the derived largest component carries most of it)
alpha              half of 1/255                   half of 1/255        half of 1/255
DC colour (f_dc)   half of 1/(0.15·255)            half of 1/(255 C0)   half of colour range/255, / C0
SH rest            1/32 + 1/256 (band 1, 5 bits),  not stored           1/32 (8 bits over [−4, 4])
                   1/16 + 1/256 (bands 2-3, 4 b.)
=================  ==============================  ===================  ==================================

.splat's 0.01 is ½ of its 1/128 step doubled by renormalisation, with room for splat-transform's ``b/255·2 − 1``
decoding of the same byte. The splat-transform tests need its CLI: ``.ci/run`` installs it from the npm registry and
sets ``TWOXPLAT_SPLAT_TRANSFORM``; elsewhere they skip with the reason, and fail in CI (``TWOXPLAT_REQUIRE_SHARED``).
"""

from __future__ import annotations

import gzip
import math
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.errors import ReconstructionError
from twoxplat.gaussians import MODE_KEY, SH_C0, Gaussians
from twoxplat.io import splat_formats
from twoxplat.io.ply import read_ply, write_ply

REPO = Path(__file__).resolve().parents[1]
REQUIRE_SHARED_ENV = "TWOXPLAT_REQUIRE_SHARED"  # set by .ci/run (tests/conftest.py): a missing tool fails there
runner = CliRunner()
SUFFIX = {"spz": ".spz", "splat": ".splat", "compressed-ply": ".compressed.ply", "ply": ".ply"}
WEB = ("spz", "splat", "compressed-ply")
EXTENT = 4.0  # positions in [-2, 2]³
SCALE_RANGE = (-6.0, -1.0)


def scene(n: int = 600, degree: int = 3, seed: int = 0) -> Gaussians:
    """Random Gaussians inside every format's range: colours in (0, 1), SH rest in [−0.9, 0.9], alphas in bytes."""
    gen = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2
    dc = ((torch.rand(n, 1, 3, generator=gen) * 0.9 + 0.05) - 0.5) / SH_C0
    return Gaussians(
        means=torch.rand(n, 3, generator=gen) * EXTENT - EXTENT / 2,
        quats=torch.randn(n, 4, generator=gen),
        log_scales=torch.rand(n, 3, generator=gen) * (SCALE_RANGE[1] - SCALE_RANGE[0]) + SCALE_RANGE[0],
        opacity_logits=torch.randn(n, generator=gen).clamp(-4, 4),
        sh=torch.cat([dc, torch.rand(n, k - 1, 3, generator=gen) * 1.8 - 0.9], dim=1),
        metadata={"producer": "test"},
    )


def tolerances(fmt: str, degree: int) -> dict[str, float | np.ndarray]:
    """Per-field bounds of the table above; ``rest`` is one bound per SH coefficient ``[K−1, 1]``."""
    eps = 1e-5
    k = (degree + 1) ** 2
    band = np.floor(np.sqrt(np.arange(1, k)))[:, None]
    half_step = {11: 0.5 / 2047, 10: 0.5 / 1023}
    common = {"alpha": 0.5 / 255 + eps}
    if fmt == "spz":
        return {**common, "pos": 2.0**-13 + eps, "log_scale": 1 / 32 + eps, "quat": 0.003,
                "dc": 0.5 / (0.15 * 255) + eps, "rest": np.where(band == 1, 1 / 32, 1 / 16) + 1 / 256 + eps}
    if fmt == "splat":
        return {**common, "pos": 0.0, "log_scale": 1e-6, "quat": 0.01, "dc": 0.5 / 255 / SH_C0 + eps}
    per_axis = np.array([half_step[11], half_step[10], half_step[11]])
    return {**common, "pos": EXTENT * per_axis + eps, "log_scale": (SCALE_RANGE[1] - SCALE_RANGE[0]) * per_axis + eps,
            "quat": 0.003, "dc": 0.9 * 0.5 / 255 / SH_C0 + eps, "rest": np.full((k - 1, 1), 1 / 32 + eps)}


def assert_within(ours: Gaussians, original: Gaussians, fmt: str) -> None:
    """``ours`` (decoded) equals ``original`` within the quantisation of ``fmt``, field by field."""
    tol = tolerances(fmt, original.sh_degree)
    assert len(ours) == len(original)

    def check(name: str, a: torch.Tensor, b: torch.Tensor, bound) -> None:
        err = (a.double() - b.double()).abs().numpy()
        assert (err <= bound).all(), f"{fmt} {name}: max error {err.max():.3g} > tolerance {np.max(bound):.3g}"

    check("position", ours.means, original.means, tol["pos"])
    check("log scale", ours.log_scales, original.log_scales, tol["log_scale"])
    unit = original.quats / original.quats.norm(dim=1, keepdim=True)
    same_sign = torch.where(((ours.quats * unit).sum(dim=1, keepdim=True) < 0), -ours.quats, ours.quats)
    check("rotation", same_sign, unit, tol["quat"])
    check("alpha", torch.sigmoid(ours.opacity_logits), torch.sigmoid(original.opacity_logits), tol["alpha"])
    check("DC colour", ours.sh[:, 0], original.sh[:, 0], tol["dc"])
    if fmt == "splat":
        assert ours.sh_degree == 0
    else:
        assert ours.sh_degree == original.sh_degree
        if original.sh_degree:
            check("SH rest", ours.sh[:, 1:], original.sh[:, 1:], tol["rest"])


def in_file_order(g: Gaussians, fmt: str) -> Gaussians:
    """``g`` in the order our encoder writes ``fmt`` (compressed PLY: Morton order)."""
    if fmt != "compressed-ply":
        return g
    return g.subset(torch.from_numpy(splat_formats.morton_order(g.means.numpy())))


def convert(*args) -> object:
    return runner.invoke(app, ["convert", *map(str, args)])


# ================================================================================ ours -> ours
@pytest.mark.parametrize("degree", [0, 1, 3])
@pytest.mark.parametrize("fmt", WEB)
def test_round_trip_within_quantisation(tmp_path, fmt, degree):
    g = scene(degree=degree, seed=degree)
    path = splat_formats.write_gaussians(tmp_path / f"s{SUFFIX[fmt]}", g, fmt)
    assert splat_formats.detect_format(path) == fmt
    back = splat_formats.read_gaussians(path)
    assert_within(back, in_file_order(g, fmt), fmt)
    assert back.metadata == (g.metadata if fmt == "compressed-ply" else {})


@pytest.mark.parametrize("fmt", WEB)
def test_cli_converts_ply_to_format_and_back(tmp_path, fmt):
    g = scene(n=300)
    write_ply(tmp_path / "in.ply", g)
    out = tmp_path / f"out{SUFFIX[fmt]}"
    result = convert(tmp_path / "in.ply", "-o", out, "--json")
    assert result.exit_code == 0, result.output
    assert f'"to": "{fmt}"' in result.output and '"gaussians": 300' in result.output
    result = convert(out, "-o", tmp_path / "back.ply")
    assert result.exit_code == 0, result.output
    assert_within(read_ply(tmp_path / "back.ply"), in_file_order(g, fmt), fmt)


def test_to_names_the_format_when_the_extension_does_not(tmp_path):
    write_ply(tmp_path / "in.ply", scene(n=50))
    assert convert(tmp_path / "in.ply", "-o", tmp_path / "web.bin").exit_code == 2  # no format in the name
    result = convert(tmp_path / "in.ply", "-o", tmp_path / "web.bin", "--to", "spz")
    assert result.exit_code == 0, result.output
    assert splat_formats.detect_format(tmp_path / "web.bin") == "spz"


def test_what_a_format_drops_is_said(tmp_path, capsys):
    g = scene(n=50)
    g.opacity_sh = torch.zeros(50, 9)
    splat_formats.write_gaussians(tmp_path / "s.splat", g, "splat")
    err = capsys.readouterr().err
    assert "SH bands 1-3" in err and "opacity_sh" in err and "metadata" in err
    assert err.count("\n") == 1  # one line
    splat_formats.write_gaussians(tmp_path / "s.compressed.ply", g, "compressed-ply")
    err = capsys.readouterr().err
    assert "opacity_sh" in err and "SH bands" not in err and "metadata" not in err


def test_the_antialiased_mode_survives_spz_and_is_named_when_splat_drops_it(tmp_path, capsys):
    """A classical splat is fitted in gsplat's antialiased mode; rendered classic it loses about 2 dB (fox)."""
    g = scene(n=50)
    g.metadata = {MODE_KEY: "antialiased"}
    assert splat_formats.read_gaussians(splat_formats.write_gaussians(tmp_path / "a.spz", g, "spz")).metadata == {
        MODE_KEY: "antialiased"}
    g.metadata = {MODE_KEY: "classic"}
    assert splat_formats.read_gaussians(splat_formats.write_gaussians(tmp_path / "c.spz", g, "spz")).metadata == {}
    capsys.readouterr()
    g.metadata = {MODE_KEY: "antialiased"}
    splat_formats.write_gaussians(tmp_path / "a.splat", g, "splat")
    assert "--rasterize-mode antialiased" in capsys.readouterr().err


def test_values_beyond_a_format_are_clamped_with_a_warning(tmp_path, capsys):
    g = scene(n=50, degree=1)
    g.log_scales[:3] = 7.0  # SPZ stores log σ up to 5.94: 9 values
    g.sh[:2, 1] = 1.5  # and SH in [−1, 1): 6 values
    path = splat_formats.write_gaussians(tmp_path / "s.spz", g, "spz")
    assert "clamped to it (scales 9, SH 6)" in capsys.readouterr().err
    back = splat_formats.read_gaussians(path)
    assert torch.allclose(back.log_scales[:3], torch.tensor(255 / 16 - 10))


# ================================================================================ NaN/Inf, bad files, outputs
def test_nonfinite_values_never_reach_a_file(tmp_path, capsys):
    g = scene(n=40)
    g.means[3, 1] = float("nan")
    g.log_scales[7, 0] = float("inf")
    for fmt in WEB:
        with pytest.raises(ReconstructionError, match="2 of 40 Gaussians have NaN/Inf"):
            splat_formats.write_gaussians(tmp_path / f"a{SUFFIX[fmt]}", g, fmt)
        assert not (tmp_path / f"a{SUFFIX[fmt]}").exists()
        path = splat_formats.write_gaussians(tmp_path / f"b{SUFFIX[fmt]}", g, fmt, drop_nonfinite=True)
        assert len(splat_formats.read_gaussians(path)) == 38
    # A .ply with NaN rows converts without them (dropped, with a warning, when it is read).
    _write_raw_ply(tmp_path / "nan.ply", g)
    capsys.readouterr()
    result = convert(tmp_path / "nan.ply", "-o", tmp_path / "nan.spz")
    assert result.exit_code == 0, result.output
    assert "dropped 2 of 40" in result.output
    assert len(splat_formats.read_gaussians(tmp_path / "nan.spz")) == 38


def _write_raw_ply(path: Path, g: Gaussians) -> None:
    """A minimal float PLY with the NaN/Inf values kept (``write_ply`` refuses them)."""
    n = len(g)
    cols = {"x": g.means[:, 0], "y": g.means[:, 1], "z": g.means[:, 2],
            **{f"f_dc_{c}": g.sh[:, 0, c] for c in range(3)}, "opacity": g.opacity_logits,
            **{f"scale_{c}": g.log_scales[:, c] for c in range(3)}, **{f"rot_{c}": g.quats[:, c] for c in range(4)}}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}",
              *(f"property float {name}" for name in cols), "end_header"]
    body = torch.stack(list(cols.values()), dim=1).numpy().astype("<f4").tobytes()
    path.write_bytes("\n".join(header).encode() + b"\n" + body)


def _bad_files(tmp_path: Path) -> dict[str, Path]:
    good = tmp_path / "good"
    good.mkdir()
    g = scene(n=300, degree=1)
    files = {fmt: splat_formats.write_gaussians(good / f"s{SUFFIX[fmt]}", g, fmt) for fmt in WEB}
    spz = gzip.decompress(files["spz"].read_bytes())
    cases = {
        "truncated.spz": files["spz"].read_bytes()[:-40],
        "short-stream.spz": gzip.compress(spz[:-100], mtime=0),
        "wrong-magic.spz": gzip.compress(b"XXXX" + spz[4:], mtime=0),
        "not-gzip.spz": b"hello world, not an spz",
        "version4.spz": b"NGSP" + struct.pack("<I", 4) + bytes(24),
        "odd-size.splat": files["splat"].read_bytes()[:-5],
        "truncated.compressed.ply": files["compressed-ply"].read_bytes()[:-1000],
        "few-chunks.compressed.ply": files["compressed-ply"].read_bytes().replace(b"element chunk 2", b"element chunk 1"),
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    return {name: tmp_path / name for name in cases}


def test_bad_files_are_bad_input_naming_the_file(tmp_path):
    for name, path in _bad_files(tmp_path).items():
        result = convert(path, "-o", tmp_path / f"{name}.out.ply")
        assert result.exit_code == 3, (name, result.output)
        message = result.output.strip().splitlines()[-1]
        assert str(path) in message or path.name in message, (name, message)
        assert not (tmp_path / f"{name}.out.ply").exists()
    assert "--spz-version 3" in convert(tmp_path / "version4.spz", "-o", tmp_path / "v4.ply").output


def test_existing_output_is_refused_without_overwrite(tmp_path):
    write_ply(tmp_path / "in.ply", scene(n=50))
    out = tmp_path / "out.spz"
    out.write_bytes(b"keep me")
    result = convert(tmp_path / "in.ply", "-o", out)
    assert result.exit_code == 4, result.output
    assert out.read_bytes() == b"keep me"
    assert convert(tmp_path / "in.ply", "-o", out, "--overwrite").exit_code == 0
    assert splat_formats.detect_format(out) == "spz"


@pytest.mark.parametrize("fmt", WEB)
def test_same_input_same_bytes(tmp_path, fmt):
    g = scene(n=400)
    a = splat_formats.write_gaussians(tmp_path / f"a{SUFFIX[fmt]}", g, fmt).read_bytes()
    b = splat_formats.write_gaussians(tmp_path / f"b{SUFFIX[fmt]}", g, fmt).read_bytes()
    assert a == b


# ================================================================================ the independent reader
def _splat_transform_command() -> list[str] | None:
    """How to run splat-transform: ``TWOXPLAT_SPLAT_TRANSFORM``, the checkout's ``.ci/run`` install, or PATH."""
    candidates = [os.environ.get("TWOXPLAT_SPLAT_TRANSFORM"),
                  str(REPO / ".cache" / "splat-transform" / "node_modules" / ".bin" / "splat-transform"),
                  shutil.which("splat-transform")]  # fmt: skip
    found = next((c for c in candidates if c and Path(c).is_file()), None)
    return [found] if found and shutil.which("node") else None


@pytest.fixture(scope="module")
def splat_transform():
    """``run(*args)``: splat-transform with these arguments (offline, local files), output checked."""
    command = _splat_transform_command()
    if command is None:
        reason = ("PlayCanvas splat-transform not found (set TWOXPLAT_SPLAT_TRANSFORM, or npm install "
                  "@playcanvas/splat-transform; .ci/run does)")
        if os.environ.get(REQUIRE_SHARED_ENV, "").strip().lower() in ("1", "true", "yes"):
            pytest.fail(f"{reason} ({REQUIRE_SHARED_ENV} is set, so this is an error, not a skip)", pytrace=False)
        pytest.skip(reason)

    def run(*args) -> None:
        done = subprocess.run([*command, "-q", "-w", *map(str, args)], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stdout + done.stderr

    return run


@pytest.mark.parametrize("degree", [1, 3])
@pytest.mark.parametrize("fmt", WEB)
def test_splat_transform_reads_our_files(tmp_path, splat_transform, fmt, degree):
    """ours -> splat-transform -> .ply, read by our .ply reader, equals the original within the quantisation."""
    g = scene(n=700, degree=degree, seed=10 + degree)
    ours = splat_formats.write_gaussians(tmp_path / f"s{SUFFIX[fmt]}", g, fmt)
    splat_transform(ours, tmp_path / "theirs.ply")
    assert_within(read_ply(tmp_path / "theirs.ply"), in_file_order(g, fmt), fmt)


def _nearest(decoded: Gaussians, original: Gaussians) -> Gaussians:
    """``original`` reordered to match ``decoded`` (splat-transform writes compressed PLY in its own Morton order):
    each decoded splat's nearest original centre, which must be a one-to-one match."""
    index = torch.cdist(decoded.means.double(), original.means.double()).argmin(dim=1)
    assert len(set(index.tolist())) == len(original)
    return original.subset(index)


@pytest.mark.parametrize("fmt", ["spz", "compressed-ply"])
def test_we_read_splat_transform_files(tmp_path, splat_transform, fmt):
    """.ply -> splat-transform -> format (SPZ as version 3: we read gzip SPZ) -> our reader, within the quantisation."""
    g = scene(n=700, degree=3, seed=5)
    write_ply(tmp_path / "in.ply", g)
    out = tmp_path / f"theirs{SUFFIX[fmt]}"
    splat_transform(*(["--spz-version", "3"] if fmt == "spz" else []), tmp_path / "in.ply", out)
    ours = splat_formats.read_gaussians(out)
    assert_within(ours, _nearest(ours, g) if fmt == "compressed-ply" else g, fmt)


def test_splat_transform_spz_version_4_is_refused_clearly(tmp_path, splat_transform):
    write_ply(tmp_path / "in.ply", scene(n=50))
    splat_transform(tmp_path / "in.ply", tmp_path / "v4.spz")
    result = convert(tmp_path / "v4.spz", "-o", tmp_path / "v4.ply")
    assert result.exit_code == 3 and "--spz-version 3" in result.output, result.output


def test_tolerances_are_not_vacuous():
    """The bounds are about one quantisation step: a file off by two steps would fail."""
    assert tolerances("spz", 3)["pos"] < 2 * 2.0**-12
    assert tolerances("splat", 0)["quat"] < 2 / 128 + 1e-9
    assert math.isclose(float(tolerances("compressed-ply", 3)["rest"].max()), 1 / 32, rel_tol=1e-3)
