"""CPU (numba) rasteriser against the dense PyTorch oracle: forward, gradients of every input, edge cases."""

from __future__ import annotations

import pytest
import torch

from twoxplat.render import rasterization

W, H = 37, 29  # not multiples of the 16-pixel tile on purpose
INPUTS = ("means", "quats", "scales", "opacities", "colors", "viewmats", "Ks", "backgrounds")


def make_scene(n=120, views=2, sh_degree=1, per_view_opacity=False, features=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([0.9, 0.7, 0.6]) + torch.tensor([0.0, 0.0, 3.5])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.rand(n, 3, generator=g) * 2.0 - 3.5)
    shape = (views, n) if per_view_opacity else (n,)
    opacities = torch.rand(shape, generator=g) * 0.9 + 0.05
    if sh_degree is None:
        colors = torch.rand(n, features, generator=g)
    else:
        colors = torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g) * 0.4
    viewmats = torch.eye(4).repeat(views, 1, 1)
    for v in range(views):
        a = 0.15 * v
        viewmats[v, :3, :3] = torch.tensor(
            [[1.0, 0.0, 0.0], [0.0, torch.cos(torch.tensor(a)), -torch.sin(torch.tensor(a))],
             [0.0, torch.sin(torch.tensor(a)), torch.cos(torch.tensor(a))]]
        )
        viewmats[v, :3, 3] = torch.tensor([0.2 * v, -0.1 * v, 0.3 * v])
    Ks = torch.tensor([[34.0, 0.0, 18.0], [0.0, 31.0, 15.5], [0.0, 0.0, 1.0]]).repeat(views, 1, 1)
    Ks[:, 0, 0] += torch.arange(views) * 2.0
    n_bg = 3 if sh_degree is not None else features
    backgrounds = torch.rand(views, n_bg, generator=g)
    return dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors, viewmats=viewmats,
                Ks=Ks, backgrounds=backgrounds)


def render(scene, backend, sh_degree, render_mode="RGB", dtype=torch.float32, grad=True, **kw):
    x = {k: v.to(dtype).clone().requires_grad_(grad) for k, v in scene.items()}
    colors, alphas, meta = rasterization(
        x["means"], x["quats"], x["scales"], x["opacities"], x["colors"], x["viewmats"], x["Ks"], W, H,
        sh_degree=sh_degree, backgrounds=x["backgrounds"], render_mode=render_mode, backend=backend, **kw,
    )
    grads = None
    if grad:
        g = torch.Generator().manual_seed(7)
        w_c = torch.randn(colors.shape, generator=g).to(dtype)
        w_a = torch.randn(alphas.shape, generator=g).to(dtype)
        loss = (colors * w_c).sum() + (alphas * w_a).sum()
        params = [x[k] for k in INPUTS]
        grads = dict(zip(INPUTS, torch.autograd.grad(loss, params, allow_unused=True)))
    return colors.detach(), alphas.detach(), meta, grads


def assert_rel(a, b, tol, name=""):
    a, b = a.double(), b.double()
    scale = b.abs().max().item()
    err = (a - b).abs().max().item()
    assert err <= tol * scale + 1e-7, f"{name}: max abs error {err:.3g} vs max |ref| {scale:.3g}"


def compare(scene, sh_degree, render_mode="RGB", **kw):
    c, a, meta, g = render(scene, "cpu", sh_degree, render_mode, **kw)
    rc, ra, rmeta, rg = render(scene, "reference", sh_degree, render_mode, dtype=torch.float64, **kw)
    assert meta["backend"] == "cpu" and rmeta["backend"] == "reference"
    assert torch.equal(meta["radii"], rmeta["radii"])
    assert_rel(c, rc, 2e-5, "colors")
    assert_rel(a, ra, 2e-5, "alphas")
    for k in INPUTS:
        if rg[k] is None:
            assert g[k] is None or g[k].abs().max() == 0, k
            continue
        assert g[k] is not None, k
        assert_rel(g[k], rg[k], 2e-3, f"grad {k}")
    return c, a, g


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
def test_sh_degrees_match_oracle(sh_degree):
    compare(make_scene(sh_degree=sh_degree, seed=sh_degree), sh_degree)


def test_plain_features_per_view_opacity():
    scene = make_scene(sh_degree=None, features=5, per_view_opacity=True, views=3, seed=11)
    compare(scene, None)


def test_per_view_features():
    scene = make_scene(sh_degree=None, features=2, views=2, seed=12)
    scene["colors"] = torch.rand(2, scene["means"].shape[0], 2, generator=torch.Generator().manual_seed(1))
    compare(scene, None)


@pytest.mark.parametrize("mode", ["D", "ED", "RGB+D", "RGB+ED"])
def test_depth_modes_match_oracle(mode):
    c, a, _ = compare(make_scene(seed=3, per_view_opacity=True), 1, mode)
    assert c.shape[-1] == (1 if mode in ("D", "ED") else 4)


def test_expected_depth_is_depth_over_alpha_and_zero_on_empty_pixels():
    scene = make_scene(n=30, seed=4)
    scene["means"][:, 0] += 2.0  # leave the left part of the images empty
    d, a, _, _ = render(scene, "cpu", 1, "D", grad=False)
    ed, a2, _, _ = render(scene, "cpu", 1, "ED", grad=False)
    torch.testing.assert_close(a, a2)
    empty = a[..., 0] == 0
    assert empty.any() and (ed[..., 0][empty] == 0).all()
    torch.testing.assert_close(ed[~empty], (d / a)[~empty], rtol=1e-5, atol=1e-6)


def test_edge_case_gaussians():
    """Behind the camera, beyond far, off-image, huge, tiny, nearly transparent and opaque Gaussians."""
    scene = make_scene(n=40, views=2, seed=5)
    m, s, o = scene["means"], scene["scales"], scene["opacities"]
    m[0] = torch.tensor([0.0, 0.0, -2.0])  # behind
    m[1] = torch.tensor([0.1, 0.0, 0.005])  # closer than near in view 0 (identity pose)
    m[2] = torch.tensor([50.0, 0.0, 3.0])  # far off-image
    m[3] = torch.tensor([0.0, 0.0, 3.0]); s[3] = torch.tensor([3.0, 2.0, 1.0])  # huge, covers everything
    m[4] = torch.tensor([0.05, 0.02, 3.0]); s[4] = torch.tensor([1e-5, 1e-5, 1e-5])  # tiny (eps2d dominates)
    o[5] = 0.5 / 255  # below the alpha threshold: culled
    o[6] = 0.995  # nearly opaque: stops pixels early
    m[7] = torch.tensor([1.0, 0.0, 3.5]); s[7] = torch.tensor([0.5, 0.002, 0.002])  # needle
    c, a, meta, _ = render(scene, "cpu", 1, grad=False, far_plane=100.0)
    radii = meta["radii"]
    assert (radii[:, 0] == 0).all() and (radii[0, 1] == 0).all() and (radii[:, 5] == 0).all()
    assert (radii[:, 3] > 0).all()
    compare(scene, 1, far_plane=100.0)


def test_radius_clip_and_near_far():
    scene = make_scene(seed=6)
    _, _, meta, _ = render(scene, "cpu", 1, grad=False, radius_clip=2.0)
    r = meta["radii"]
    assert ((r == 0).all(-1) | (r > 2).any(-1)).all()
    compare(scene, 1, radius_clip=2.0, near_plane=3.0, far_plane=4.0)


def test_empty_scene_and_all_culled():
    scene = make_scene(n=10, seed=8)
    scene["means"][:, 2] = -5.0  # everything behind the cameras
    c, a, _, g = render(scene, "cpu", 1)
    assert (a == 0).all()
    torch.testing.assert_close(c, scene["backgrounds"][:, None, None, :].expand_as(c))
    assert g["means"].abs().max() == 0
    torch.testing.assert_close(g["backgrounds"], render(scene, "reference", 1)[3]["backgrounds"])
    empty = {k: (v[:0] if k in ("means", "quats", "scales", "opacities", "colors") else v) for k, v in scene.items()}
    c, a, _, _ = render(empty, "cpu", 1, grad=False)
    assert c.shape == (2, H, W, 3) and (a == 0).all()


def test_deterministic():
    scene = make_scene(n=300, views=2, sh_degree=2, seed=9, per_view_opacity=True)
    c1, a1, _, g1 = render(scene, "cpu", 2, "RGB+ED")
    c2, a2, _, g2 = render(scene, "cpu", 2, "RGB+ED")
    assert torch.equal(c1, c2) and torch.equal(a1, a2)
    for k in INPUTS:
        assert torch.equal(g1[k], g2[k]), k


def test_float64_inputs_keep_dtype():
    scene = make_scene(n=20, seed=10)
    c, a, _, g = render(scene, "cpu", 1, dtype=torch.float64)
    assert c.dtype == a.dtype == torch.float64
    assert all(v.dtype == torch.float64 for v in g.values())


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
def test_numba_sh_colors_match_torch(sh_degree):
    """The numba SH kernel (values and gradients to coeffs, means and viewmats) against twoxplat.sh autograd,
    with extra coefficients beyond the degree and colours clamped at 0."""
    from twoxplat.render.backends.cpu import sh_colors_cpu
    from twoxplat.render.projection import sh_colors

    g = torch.Generator().manual_seed(20 + sh_degree)
    n, views = 50, 3
    coeffs = torch.randn(n, 16, 3, generator=g, dtype=torch.float64) * 0.6
    means = torch.randn(n, 3, generator=g, dtype=torch.float64)
    viewmats = make_scene(n=1, views=views)["viewmats"].double()
    weights = torch.randn(views, n, 3, generator=g, dtype=torch.float64)
    results = []
    for fn in (sh_colors, sh_colors_cpu):
        x = [t.clone().requires_grad_() for t in (coeffs, means, viewmats)]
        rgb = fn(*x, sh_degree)
        grads = torch.autograd.grad((rgb * weights).sum(), x, allow_unused=True)
        results.append([rgb.detach()] + [torch.zeros_like(t) if d is None else d for t, d in zip(x, grads)])
    if sh_degree > 0:
        assert (results[0][0] == 0).any()  # the clamp is exercised
    for name, a, b in zip(("rgb", "coeffs", "means", "viewmats"), *results):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-12, msg=name)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_depth_order_is_a_stable_sort_with_culled_last(dtype):
    from twoxplat.render.backends.cpu.sort import depth_order

    g = torch.Generator().manual_seed(30)
    depths = (torch.rand(3, 500, generator=g, dtype=torch.float64) * 6 - 1).to(dtype)
    depths[:, 100:200] = depths[:, 200:300]  # ties keep the index order
    depths[0, :3] = torch.tensor([0.0, -0.0, 0.0], dtype=dtype)
    visible = torch.rand(3, 500, generator=g) > 0.3
    expected = torch.sort(depths.masked_fill(~visible, float("inf")), dim=1, stable=True).indices
    assert torch.equal(torch.from_numpy(depth_order(depths.numpy(), visible.numpy())).long(), expected)


@pytest.mark.parametrize("radius_clip", [0.0, 1.5])
def test_numba_projection_matches_torch_with_radii(radius_clip):
    """The numba projection (values, float32 in and out) and its in-kernel radii against the torch projection and
    compute_radii, per-view opacities included; gradients of every input against torch autograd (float64)."""
    from twoxplat.render.backends.cpu import project_gaussians_cpu
    from twoxplat.render.projection import compute_radii, project_gaussians

    scene = make_scene(n=200, views=3, per_view_opacity=True, seed=40)
    args = [scene[k].double() for k in ("means", "quats", "scales", "viewmats", "Ks")]
    ref = project_gaussians(*args, W, H)
    ref_radii = compute_radii(ref, scene["opacities"].double(), W, H, radius_clip)
    ours = project_gaussians_cpu(*[a.float() for a in args], W, H, opacities=scene["opacities"], radius_clip=radius_clip)
    assert ours.means2d.dtype == torch.float32 and ours.radii.dtype == torch.int32
    assert torch.equal(ours.radii, ref_radii) and (ref_radii > 0).any() and (ref_radii == 0).any()
    assert torch.equal(ours.valid, ref.valid)
    for name in ("means2d", "conics", "depths", "cov2d"):
        # float32 chains against float64: 1e-5 relative, whatever vector unit the numba kernel was built for
        torch.testing.assert_close(getattr(ours, name).double(), getattr(ref, name), rtol=1e-5, atol=1e-5, msg=name)
    assert project_gaussians_cpu(*args, W, H).radii is None

    g = torch.Generator().manual_seed(41)
    grads = []
    for fn in (project_gaussians, project_gaussians_cpu):
        x = [a.clone().requires_grad_() for a in args]
        proj = fn(*x, W, H)
        keep = proj.valid[..., None].double()
        loss = sum((t * keep * torch.randn(t.shape, generator=g, dtype=torch.float64)).sum()
                   for t in (proj.means2d, proj.conics, proj.depths[..., None]))
        grads.append(torch.autograd.grad(loss, x))
        g.manual_seed(41)
    for name, a, b in zip(("means", "quats", "scales", "viewmats", "Ks"), *grads):
        torch.testing.assert_close(b, a, rtol=1e-8, atol=1e-9, msg=name)


def test_first_compilation_is_announced_once(tmp_path, monkeypatch, capsys):
    """A kernel without a numba cache entry is announced before it compiles; once cached, nothing is said."""
    import importlib.util

    from twoxplat import console
    from twoxplat.render.backends.cpu import jit as cpu

    source = tmp_path / f"kernels_{tmp_path.name}.py"  # a new file: no cache entry can exist for it
    source.write_text("from numba import njit\n\n@njit(cache=True)\ndef twice(x):\n    return 2 * x\n")
    spec = importlib.util.spec_from_file_location(source.stem, source)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    console.set_quiet(False)
    monkeypatch.setattr(cpu, "compile_state", {"announced": False})
    assert cpu.uncached_kernels(module.twice) == ["twice"]
    cpu.announce_compilation(module.twice)
    cpu.announce_compilation(module.twice)
    err = capsys.readouterr().err
    assert err.count("compiling CPU kernels, once") == 1 and str(cpu.kernel_cache_dir()) in err
    assert module.twice(21) == 42
    assert cpu.uncached_kernels(module.twice) == []  # compiled in this process (and cached on disk)
    spec.loader.exec_module(module)  # a fresh dispatcher, as in the next process: loads from the cache
    assert cpu.uncached_kernels(module.twice) == []
    monkeypatch.setattr(cpu, "compile_state", {"announced": False})
    cpu.announce_compilation(module.twice)
    assert "compiling" not in capsys.readouterr().err
