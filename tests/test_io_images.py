"""Image folders: listing, decoding (bit depths, alpha, EXIF), writing, preprocessing helpers."""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest
import torch
from PIL import Image

from twoxplat.cameras import Cameras
from twoxplat.errors import BadInputError, OutputExistsError
from twoxplat.io import images as images_mod
from twoxplat.io.images import check_same_size, list_images, load_image, load_images, write_image
from twoxplat.io.preprocess import load_views, plan_resize_crop, resize_crop

RNG = np.random.default_rng(7)


def _oiio_write(path, arr, fmt, unassociated=False):
    h, w, c = arr.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    if unassociated:
        spec.attribute("oiio:UnassociatedAlpha", 1)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    assert out.write_image(np.ascontiguousarray(arr))
    out.close()


def _rgb8(h=5, w=7):
    return RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)


@pytest.fixture(autouse=True)
def _reset_orientation_warning(monkeypatch):
    monkeypatch.setitem(images_mod._state, "orientation_warned", False)


# ------------------------------------------------------------------------------------------------- listing
def test_list_images_sorted_recursive_and_skips_non_images(tmp_path, capsys):
    for name in ["b.png", "a.JPG", "sub/c.png"]:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(_rgb8()).save(tmp_path / name, format="PNG" if name.endswith("png") else "JPEG")
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "poses_bounds.npy").write_bytes(b"\x93NUMPY")
    (tmp_path / ".DS_Store").write_bytes(b"junk")
    (tmp_path / ".hidden").mkdir()
    Image.fromarray(_rgb8()).save(tmp_path / ".hidden" / "x.png")

    assert list_images(tmp_path) == ["a.JPG", "b.png", "sub/c.png"]
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "skipped 2 non-image file(s)" in err and "notes.txt" in err


def test_list_images_corrupt_file_named(tmp_path):
    Image.fromarray(_rgb8()).save(tmp_path / "good.png")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 20)
    with pytest.raises(BadInputError, match="broken.png: corrupt or unreadable image") as exc:
        list_images(tmp_path)
    assert "\n" not in str(exc.value)


def test_list_images_missing_empty_and_file(tmp_path):
    with pytest.raises(BadInputError, match="image folder not found"):
        list_images(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BadInputError, match="empty: no images found"):
        list_images(tmp_path / "empty")
    (tmp_path / "f.png").write_bytes(b"")
    with pytest.raises(BadInputError, match="expected a folder"):
        list_images(tmp_path / "f.png")


# ------------------------------------------------------------------------------------------------ decoding
def test_load_8bit_rgb_png_exact(tmp_path):
    arr = _rgb8()
    Image.fromarray(arr).save(tmp_path / "x.png")
    out = load_image(tmp_path / "x.png")
    assert out.dtype == np.float32 and out.shape == (5, 7, 3)
    assert np.array_equal(out, arr.astype(np.float32) / 255.0)


def test_load_jpeg_matches_pillow(tmp_path):
    Image.fromarray(_rgb8(16, 16)).save(tmp_path / "x.jpg", quality=90)
    expected = np.asarray(Image.open(tmp_path / "x.jpg"), dtype=np.float32) / 255.0
    assert np.array_equal(load_image(tmp_path / "x.jpg"), expected)


def test_load_grayscale_and_palette(tmp_path):
    gray = RNG.integers(0, 256, (4, 6), dtype=np.uint8)
    Image.fromarray(gray, mode="L").save(tmp_path / "g.png")
    out = load_image(tmp_path / "g.png")
    assert out.shape == (4, 6, 3) and np.array_equal(out[..., 1], gray / np.float32(255.0))
    assert np.array_equal(out[..., 0], out[..., 2])

    rgb = Image.fromarray(_rgb8(4, 6))
    pal = rgb.convert("P", palette=Image.Palette.ADAPTIVE, colors=8)
    pal.save(tmp_path / "p.png")
    expected = np.asarray(pal.convert("RGB"), dtype=np.float32) / 255.0
    assert np.array_equal(load_image(tmp_path / "p.png"), expected)

    pal.info["transparency"] = 0  # palette index 0 becomes fully transparent -> white
    pal.save(tmp_path / "pt.png", transparency=0)
    out = load_image(tmp_path / "pt.png")
    idx = np.asarray(pal)
    assert np.all(out[idx == 0] == 1.0)
    assert np.array_equal(out[idx != 0], expected[idx != 0])


def test_load_16bit_rgb_and_gray_keep_precision(tmp_path):
    rgb16 = RNG.integers(0, 65536, (4, 5, 3), dtype=np.uint16)
    _oiio_write(tmp_path / "rgb16.png", rgb16, "uint16")
    out = load_image(tmp_path / "rgb16.png")
    np.testing.assert_allclose(out, rgb16 / 65535.0, atol=1e-6)
    # Pillow alone would have truncated to the high byte: make sure we did better than 8 bits.
    assert np.abs(out - (rgb16 >> 8) / 255.0).max() > 1e-3

    g16 = RNG.integers(0, 65536, (4, 5, 1), dtype=np.uint16)
    _oiio_write(tmp_path / "g16.png", g16, "uint16")
    out = load_image(tmp_path / "g16.png")
    np.testing.assert_allclose(out, np.repeat(g16, 3, axis=-1) / 65535.0, atol=1e-6)


def _white_composite(rgb, alpha):
    return rgb * alpha + (1.0 - alpha)


def test_load_rgba_and_la_composite_on_white(tmp_path):
    rgba = RNG.integers(0, 256, (4, 5, 4), dtype=np.uint8)
    rgba[0, 0, 3], rgba[0, 1, 3] = 0, 255
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "a.png")
    out = load_image(tmp_path / "a.png")
    f = rgba.astype(np.float32) / 255.0
    np.testing.assert_allclose(out, _white_composite(f[..., :3], f[..., 3:]), atol=1e-6)
    assert np.all(out[0, 0] == 1.0)

    la = RNG.integers(0, 256, (4, 5, 2), dtype=np.uint8)
    Image.fromarray(la, mode="LA").save(tmp_path / "la.png")
    f = la.astype(np.float32) / 255.0
    expected = np.repeat(_white_composite(f[..., :1], f[..., 1:]), 3, axis=-1)
    np.testing.assert_allclose(load_image(tmp_path / "la.png"), expected, atol=1e-6)


def test_load_16bit_rgba_png_straight_alpha(tmp_path):
    """16-bit PNGs go through OpenImageIO, which premultiplies on read; the composite must still be right."""
    rgba = RNG.integers(0, 65536, (4, 5, 4), dtype=np.uint16)
    _oiio_write(tmp_path / "a16.png", rgba, "uint16", unassociated=True)
    f = rgba / 65535.0
    np.testing.assert_allclose(load_image(tmp_path / "a16.png"), _white_composite(f[..., :3], f[..., 3:]), atol=1e-5)


def test_load_premultiplied_tiff(tmp_path):
    straight = RNG.random((4, 5, 3)).astype(np.float32)
    alpha = RNG.random((4, 5, 1)).astype(np.float32)
    _oiio_write(tmp_path / "pm.tif", np.concatenate([straight * alpha, alpha], -1), "float")  # associated alpha
    np.testing.assert_allclose(load_image(tmp_path / "pm.tif"), _white_composite(straight, alpha), atol=1e-6)
    _oiio_write(tmp_path / "pm8.tif", np.concatenate([straight * alpha, alpha], -1), "uint8")
    np.testing.assert_allclose(load_image(tmp_path / "pm8.tif"), _white_composite(straight, alpha), atol=3 / 255)


def test_load_exr_float(tmp_path):
    rgb = RNG.random((3, 4, 3)).astype(np.float32)
    _oiio_write(tmp_path / "x.exr", rgb, "float")
    assert np.array_equal(load_image(tmp_path / "x.exr"), rgb)


def test_exif_orientation_ignored_and_warned_once(tmp_path, capsys):
    arr = _rgb8(3, 4)
    exif = Image.Exif()
    exif[0x0112] = 6
    for name in ("r1.png", "r2.png"):
        Image.fromarray(arr).save(tmp_path / name, exif=exif)
    out = load_image(tmp_path / "r1.png")
    assert out.shape == (3, 4, 3) and np.array_equal(out, arr / np.float32(255.0))  # raw grid, not rotated
    load_image(tmp_path / "r2.png")
    err = capsys.readouterr().err
    assert err.count("EXIF orientation 6") == 1 and "r1.png" in err


@pytest.mark.parametrize("orientation,camera,hint", [(6, (3, 4), True), (8, (3, 4), True), (3, (3, 4), False),
                                                     (1, (3, 4), False), (6, (8, 6), False)])
def test_a_camera_of_the_upright_picture_is_explained(tmp_path, orientation, camera, hint):
    """The stored 4x3 pixels with a camera of 3x4: said to be the EXIF-upright size only when the tag turns it."""
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(_rgb8(3, 4)).save(tmp_path / "p.jpg", exif=exif)
    error = images_mod.size_mismatch(tmp_path / "p.jpg", (4, 3), camera)
    assert isinstance(error, BadInputError) and str(error).startswith(f"{tmp_path / 'p.jpg'}: image is 4x3 but its")
    assert ("EXIF orientation" in str(error)) is hint and "\n" not in str(error)


def test_load_image_errors_name_the_file(tmp_path):
    with pytest.raises(BadInputError, match="missing.png: image file not found"):
        load_image(tmp_path / "missing.png")
    (tmp_path / "bad.jpg").write_bytes(b"not a jpeg at all")
    with pytest.raises(BadInputError, match="bad.jpg: cannot decode image") as exc:
        load_image(tmp_path / "bad.jpg")
    assert "\n" not in str(exc.value)
    good = tmp_path / "trunc.png"
    Image.fromarray(_rgb8(64, 64)).save(good)
    good.write_bytes(good.read_bytes()[:200])
    with pytest.raises(BadInputError, match="trunc.png: cannot decode image"):
        load_image(good)
    deep = tmp_path / "trunc16.png"  # the OpenImageIO route reports its own error
    _oiio_write(deep, RNG.integers(0, 65536, (64, 64, 3), dtype=np.uint16), "uint16")
    deep.write_bytes(deep.read_bytes()[: deep.stat().st_size // 2])
    with pytest.raises(BadInputError, match="trunc16.png: cannot decode image \\(.*end of file") as exc:
        load_image(deep)
    assert "\n" not in str(exc.value)


def test_load_images_and_same_size(tmp_path):
    Image.fromarray(_rgb8(4, 6)).save(tmp_path / "a.png")
    Image.fromarray(_rgb8(4, 6)).save(tmp_path / "b.png")
    Image.fromarray(_rgb8(5, 6)).save(tmp_path / "c.png")
    ims = load_images(tmp_path, ["a.png", "b.png"])
    assert check_same_size(["a.png", "b.png"], ims) == (4, 6)
    ims = load_images(tmp_path, ["a.png", "b.png", "c.png"])
    with pytest.raises(BadInputError, match=r"c.png: image size 6x5 differs from a.png \(6x4\)"):
        check_same_size(["a.png", "b.png", "c.png"], ims)


# ------------------------------------------------------------------------------------------------- writing
def test_write_png_rgb_float_and_alpha(tmp_path):
    arr = _rgb8()
    write_image(tmp_path / "u8.png", arr)
    assert np.array_equal(np.asarray(Image.open(tmp_path / "u8.png")), arr)
    write_image(tmp_path / "f.png", torch.from_numpy(arr.astype(np.float32) / 255.0))
    assert np.array_equal(np.asarray(Image.open(tmp_path / "f.png")), arr)
    mask = RNG.random((5, 7)).astype(np.float32)
    write_image(tmp_path / "alpha.png", mask)
    im = Image.open(tmp_path / "alpha.png")
    assert im.mode == "L" and np.array_equal(np.asarray(im), np.round(mask * 255).astype(np.uint8))
    with pytest.raises(ValueError, match="RGB or one channel"):
        write_image(tmp_path / "x.png", np.zeros((2, 2, 4)))
    with pytest.raises(ValueError, match="unsupported image extension"):
        write_image(tmp_path / "x.gif", arr)


def test_write_exr_depth_exact_and_atomic(tmp_path):
    depth = (RNG.random((6, 5)) * 100).astype(np.float32)
    path = write_image(tmp_path / "d.exr", depth)
    inp = oiio.ImageInput.open(str(path))
    back = inp.read_image(oiio.FLOAT)
    inp.close()
    assert back.shape == (6, 5, 1) and np.array_equal(back[..., 0], depth)
    with pytest.raises(OutputExistsError):
        write_image(path, depth)
    write_image(path, depth * 2, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.exr"]  # no temporary leftovers


def test_written_files_hold_no_timestamp(tmp_path):
    """The same pixels give the same bytes, whenever they are written (EXR headers would hold the time)."""
    import time

    depth = (RNG.random((6, 5)) * 100).astype(np.float32)
    rgb = RNG.random((6, 5, 3)).astype(np.float32)
    first = [write_image(tmp_path / f"a{ext}", arr).read_bytes() for ext, arr in ((".exr", depth), (".png", rgb))]
    time.sleep(1.05)  # the EXR date has whole seconds
    second = [write_image(tmp_path / f"b{ext}", arr).read_bytes() for ext, arr in ((".exr", depth), (".png", rgb))]
    assert first == second


# ----------------------------------------------------------------------------------------- preprocessing
def test_plan_square_crop_of_rectangular_target():
    plan = plan_resize_crop(30, 40, (12, 20))  # cover 12x20 -> 15x20, then a 12x12 square (quirk 14)
    assert (plan.resized_height, plan.resized_width, plan.out_height, plan.out_width) == (15, 20, 12, 12)
    assert (plan.top, plan.left) == (1, 4)
    plan = plan_resize_crop(378, 504, 224, square_crop=False)
    assert (plan.out_height, plan.out_width) == (224, 299)


def test_float_input_quantised_like_8bit(tmp_path):
    arr = _rgb8(30, 40)
    K = torch.tensor([[36.0, 0, 20.7], [0, 38.0, 14.6], [0, 0, 1]], dtype=torch.float64)
    ref, K_ref, _ = resize_crop(arr, K, 16)
    out, K_out, _ = resize_crop(arr.astype(np.float32) / 255.0, K, 16)
    assert torch.equal(out, ref) and torch.equal(K_out, K_ref)
    # A 16-bit file is used at 8 bits, like the official loader (and the trained model) sees it.
    rgb16 = RNG.integers(0, 65536, (30, 40, 3), dtype=np.uint16)
    _oiio_write(tmp_path / "x16.png", rgb16, "uint16")
    out16, _, _ = resize_crop(load_image(tmp_path / "x16.png"), None, 16)
    ref16, _, _ = resize_crop(np.round(rgb16 / 65535.0 * 255.0).astype(np.uint8), None, 16)
    assert torch.equal(out16, ref16)
    with pytest.raises(TypeError, match="uint8 or float"):
        resize_crop(arr.astype(np.int16), None, 16)


def _cameras(names, h, w):
    n = len(names)
    K = torch.tensor([[50.0, 0, w / 2], [0, 52.0, h / 2], [0, 0, 1]], dtype=torch.float64).expand(n, 3, 3).clone()
    return Cameras(
        names=names, w2c=torch.eye(4, dtype=torch.float64).expand(n, 4, 4).clone(), K=K,
        width=torch.full((n,), w), height=torch.full((n,), h),
    )


def test_load_views_with_cameras_and_names(tmp_path):
    names = ["v0.png", "v1.png", "v2.png"]
    arrays = [_rgb8(30, 40) for _ in names]
    for name, arr in zip(names, arrays):
        Image.fromarray(arr).save(tmp_path / name)
    cams = _cameras(names, 30, 40)
    views = load_views(tmp_path, cams, 16)
    assert views.images.shape == (3, 3, 16, 16) and views.images.dtype == torch.float32
    assert views.K.shape == (3, 3, 3) and views.K.dtype == torch.float64 and views.names == names
    for i, arr in enumerate(arrays):
        img, K, _ = resize_crop(arr, cams.K[i], 16)
        assert torch.equal(views.images[i], img) and torch.equal(views.K[i], K)
    torch.testing.assert_close(views.plans[0].invert_K(views.K[0]), cams.K[0], rtol=1e-12, atol=0)

    no_k = load_views(tmp_path, names[:2], (16, 16))
    assert no_k.K is None and torch.equal(no_k.images, views.images[:2])

    with pytest.raises(BadInputError, match=r"v0.png: image is 40x30 but its camera is 40x31"):
        load_views(tmp_path, _cameras(names, 31, 40), 16)


def test_load_views_mixed_sizes_without_crop(tmp_path):
    Image.fromarray(_rgb8(30, 40)).save(tmp_path / "a.png")
    Image.fromarray(_rgb8(40, 30)).save(tmp_path / "b.png")
    assert load_views(tmp_path, ["a.png", "b.png"], 16).images.shape == (2, 3, 16, 16)
    with pytest.raises(BadInputError, match="b.png: image size"):
        load_views(tmp_path, ["a.png", "b.png"], 16, square_crop=False)


def test_real_scene_images_match_their_cameras(data_dir):
    from twoxplat.io.colmap import read_model

    scene = data_dir / "fern"
    cams = read_model(scene / "sparse" / "0").cameras
    assert list_images(scene / "images") == cams.names
    views = load_views(scene / "images", cams.select([0, 1]), 32)
    assert views.images.shape == (2, 3, 32, 32)
    assert 0.0 <= float(views.images.min()) and float(views.images.max()) <= 1.0


def test_atomic_outputs_get_umask_permissions(tmp_path):
    import os
    import stat

    from twoxplat.io.atomic import atomic_path

    mask = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "out", is_dir=True) as tmp:
            (tmp / "a.txt").write_text("x")
        with atomic_path(tmp_path / "file.txt") as tmp:
            tmp.write_text("y")
    finally:
        os.umask(mask)
    assert stat.S_IMODE((tmp_path / "out").stat().st_mode) == 0o755
    assert stat.S_IMODE((tmp_path / "file.txt").stat().st_mode) == 0o644
