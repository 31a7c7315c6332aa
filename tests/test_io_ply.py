"""INRIA-layout Gaussian PLY: exact layout, lossless round trip, files from other tools, clear errors."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch
import trimesh
from plyfile import PlyData, PlyElement

from twoxplat.errors import BadInputError, OutputExistsError, ReconstructionError
from twoxplat.gaussians import SH_C0, Gaussians
from twoxplat.io.ply import read_ply, write_ply

STANDARD = (
    ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    + [f"f_rest_{i}" for i in range(45)]
    + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
)


def _gaussians(n=7, degree=1, opacity_sh=True, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)

    def r(*shape):
        return torch.randn(*shape, generator=g, dtype=dtype)

    a = r(n, 9) if opacity_sh else None
    return Gaussians(
        means=r(n, 3), quats=r(n, 4), log_scales=r(n, 3) - 4,
        opacity_logits=SH_C0 * a[:, 0] if opacity_sh else r(n),
        sh=r(n, (degree + 1) ** 2, 3), opacity_sh=a,
        metadata={"producer": "test", "context_views": ["a.png", "b.png"], "seed": 3, "scale": 0.1 + 0.2},
    )


def _header(path):
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    return raw[:end].decode("ascii").splitlines(), len(raw) - end


def _assert_same(a: Gaussians, b: Gaussians):
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert (a.opacity_sh is None) == (b.opacity_sh is None)
    if a.opacity_sh is not None:
        assert torch.equal(a.opacity_sh, b.opacity_sh)
    assert a.metadata == b.metadata


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("opacity_sh", [False, True])
@pytest.mark.parametrize("layout", ["inria", "compact"])
def test_round_trip_bit_exact(tmp_path, degree, opacity_sh, layout):
    g = _gaussians(degree=degree, opacity_sh=opacity_sh)
    back = read_ply(write_ply(tmp_path / "g.ply", g, layout=layout))
    assert back.sh_degree == degree
    _assert_same(g, back)


@pytest.mark.parametrize("layout", ["inria", "compact"])
def test_empty_round_trip(tmp_path, layout):
    g = _gaussians(n=0, degree=0, opacity_sh=False)
    path = write_ply(tmp_path / "g.ply", g, layout=layout)
    back = read_ply(path, allow_empty=True)
    assert len(back) == 0 and back.sh.shape == (0, 1, 3)
    with pytest.raises(BadInputError, match="no Gaussians"):  # nothing to render: refused unless asked for
        read_ply(path)


def test_inria_header_and_size(tmp_path):
    n = 11
    lines, body = _header(write_ply(tmp_path / "g.ply", _gaussians(n=n, opacity_sh=False)))
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    assert f"element vertex {n}" in lines and sum(line.startswith("element") for line in lines) == 1
    props = [line.split() for line in lines if line.startswith("property")]
    assert all(p[1] == "float" for p in props)
    assert [p[2] for p in props] == STANDARD and len(STANDARD) == 62
    assert body == n * 62 * 4  # 248 bytes per splat


def test_opacity_sh_after_standard_and_compact_layout(tmp_path):
    lines, body = _header(write_ply(tmp_path / "v.ply", _gaussians(n=4, degree=1)))
    names = [line.split()[2] for line in lines if line.startswith("property")]
    assert names == STANDARD + [f"opacity_sh_{i}" for i in range(9)] and body == 4 * 71 * 4
    lines, body = _header(write_ply(tmp_path / "c.ply", _gaussians(n=4, degree=1, opacity_sh=False), layout="compact"))
    names = [line.split()[2] for line in lines if line.startswith("property")]
    assert names == STANDARD[:9] + [f"f_rest_{i}" for i in range(9)] + STANDARD[-8:] and body == 4 * 26 * 4


def test_values_channel_major_padded_as_inria_reads_them(tmp_path):
    g = _gaussians(n=5, degree=1)
    path = write_ply(tmp_path / "g.ply", g)
    v = PlyData.read(str(path))["vertex"].data
    # INRIA's loader: f_rest sorted by suffix, reshaped (N, 3, 15) -> coefficient k of channel c at [c, k-1].
    rest = np.stack([v[f"f_rest_{i}"] for i in range(45)], 1).reshape(5, 3, 15)
    expected = torch.zeros(5, 16, 3)
    expected[:, :4] = g.sh
    assert np.array_equal(rest, expected[:, 1:].permute(0, 2, 1).numpy())
    assert np.array_equal(np.stack([v[f"f_dc_{i}"] for i in range(3)], 1), g.sh[:, 0].numpy())
    assert np.all(np.stack([v[k] for k in ("nx", "ny", "nz")]) == 0)
    assert np.array_equal(v["opacity"], g.opacity_logits.numpy())
    assert np.array_equal(np.stack([v[f"rot_{i}"] for i in range(4)], 1), g.quats.numpy())  # wxyz
    assert np.array_equal(np.stack([v[f"scale_{i}"] for i in range(3)], 1), g.log_scales.numpy())


def test_trimesh_and_plyfile_read_it(tmp_path):
    g = _gaussians(n=6, degree=3)
    path = write_ply(tmp_path / "g.ply", g)
    mesh = trimesh.load(path, process=False)
    assert len(mesh.vertices) == 6 and np.allclose(mesh.vertices, g.means.numpy())
    raw = mesh.metadata["_ply_raw"]["vertex"]["data"]
    assert list(raw.dtype.names[:62]) == STANDARD
    ply = PlyData.read(str(path))
    assert ply["vertex"].count == 6 and ply.byte_order == "<"


def test_float64_input_is_stored_as_float32(tmp_path):
    g = _gaussians(degree=2, dtype=torch.float64)
    back = read_ply(write_ply(tmp_path / "g.ply", g))
    assert back.means.dtype == torch.float32 and torch.equal(back.sh, g.sh.float())


def _foreign_ply(path, columns: dict[str, np.ndarray], dtype="<f4", comments=()):
    n = len(next(iter(columns.values())))
    data = np.empty(n, dtype=[(k, dtype) for k in columns])
    for k, col in columns.items():
        data[k] = col
    PlyData([PlyElement.describe(data, "vertex")], byte_order="<", comments=list(comments)).write(str(path))
    return path


def _gsplat_columns(g: Gaussians, n_rest_coeffs: int):
    n = len(g)
    sh = torch.zeros(n, n_rest_coeffs + 1, 3)
    sh[:, : g.sh.shape[1]] = g.sh
    rest = sh[:, 1:].permute(0, 2, 1).reshape(n, -1).numpy()
    cols = {f"f_rest_{i}": rest[:, i] for i in range(rest.shape[1])}
    cols.update({f"rot_{i}": g.quats[:, i].numpy() for i in range(4)})
    cols.update({f"scale_{i}": g.log_scales[:, i].numpy() for i in range(3)})
    cols["opacity"] = g.opacity_logits.numpy()
    cols.update({f"f_dc_{i}": g.sh[:, 0, i].numpy() for i in range(3)})
    cols.update({k: g.means[:, i].numpy() for i, k in enumerate("xyz")})
    return cols


def test_reads_gsplat_59_float_export_in_any_order(tmp_path):
    g = _gaussians(n=5, degree=3, opacity_sh=False)
    cols = _gsplat_columns(g, 15)  # no normals, unusual property order (rest, rot, scale, opacity, dc, xyz)
    cols = dict(sorted(cols.items(), key=lambda kv: -len(kv[0])))  # shuffle numbered names too
    back = read_ply(_foreign_ply(tmp_path / "gsplat.ply", cols))
    assert len(cols) == 59 and back.sh_degree == 3 and back.metadata == {}
    _assert_same(Gaussians(g.means, g.quats, g.log_scales, g.opacity_logits, g.sh), back)


def test_foreign_zero_padded_stays_degree_3_and_double_props(tmp_path):
    g = _gaussians(n=4, degree=1, opacity_sh=False)
    back = read_ply(_foreign_ply(tmp_path / "padded.ply", _gsplat_columns(g, 15)))
    assert back.sh_degree == 3 and torch.equal(back.sh[:, :4], g.sh) and torch.all(back.sh[:, 4:] == 0)
    back = read_ply(_foreign_ply(tmp_path / "d1.ply", _gsplat_columns(g, 3), dtype="<f8"))
    assert back.sh_degree == 1 and back.sh.dtype == torch.float32 and torch.equal(back.sh, g.sh)


def test_nonfinite_rows_rejected_or_dropped(tmp_path, capsys):
    g = _gaussians(n=6)
    g.means[1, 0] = float("nan")
    g.sh[4, 2, 1] = float("inf")
    with pytest.raises(ReconstructionError, match="2 of 6 Gaussians have NaN/Inf"):
        write_ply(tmp_path / "g.ply", g)
    assert not (tmp_path / "g.ply").exists()
    back = read_ply(write_ply(tmp_path / "g.ply", g, drop_nonfinite=True))
    assert "dropped 2 of 6" in capsys.readouterr().err
    keep = torch.tensor([True, False, True, True, False, True])
    _assert_same(g.subset(keep), back)


def test_overwrite_and_metadata_errors(tmp_path):
    g = _gaussians(n=2)
    path = write_ply(tmp_path / "g.ply", g)
    with pytest.raises(OutputExistsError):
        write_ply(path, g)
    write_ply(path, g, overwrite=True)
    g.metadata["bad"] = object()
    with pytest.raises(ValueError, match="not JSON-serialisable"):
        write_ply(tmp_path / "m.ply", g)
    with pytest.raises(ValueError, match="layout"):
        write_ply(tmp_path / "l.ply", _gaussians(n=2), layout="supersplat")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.ply"]


def test_read_errors_are_one_line_and_name_the_file(tmp_path):
    cases = {}
    cases["missing.ply"] = "PLY file not found"
    (tmp_path / "text.ply").write_text("hello, I am not a ply\n")
    cases["text.ply"] = "not a readable PLY file"
    pts = {k: np.arange(3, dtype=np.float32) for k in ("x", "y", "z", "red", "green", "blue")}
    _foreign_ply(tmp_path / "points.ply", pts)
    cases["points.ply"] = "missing properties f_dc_0 f_dc_1 f_dc_2 opacity"
    face = np.zeros(2, dtype=[("a", "<f4")])
    PlyData([PlyElement.describe(face, "face")]).write(str(tmp_path / "face.ply"))
    cases["face.ply"] = r"no 'vertex' element \(found: face\)"
    chunk = np.zeros(1, dtype=[("min_x", "<f4")])
    PlyData([PlyElement.describe(chunk, "chunk"), PlyElement.describe(face, "vertex")]).write(
        str(tmp_path / "compressed.ply")
    )
    cases["compressed.ply"] = "compressed splat PLY"
    cols = _gsplat_columns(_gaussians(n=2, opacity_sh=False), 3)
    del cols["f_rest_8"]
    _foreign_ply(tmp_path / "rest8.ply", cols)
    cases["rest8.ply"] = "8 f_rest properties"
    del cols["f_rest_2"]
    _foreign_ply(tmp_path / "gap.ply", cols)
    cases["gap.ply"] = r"f_rest_\* properties are not numbered"
    good = _gsplat_columns(_gaussians(n=2, opacity_sh=False), 3)
    _foreign_ply(tmp_path / "meta.ply", good, comments=["2xplat metadata {not json"])
    cases["meta.ply"] = "malformed '2xplat metadata' header comment"
    _foreign_ply(tmp_path / "deg.ply", good, comments=["2xplat sh_degree 3"])
    cases["deg.ply"] = "header says SH degree 3 but only 9 f_rest"
    truncated = write_ply(tmp_path / "trunc.ply", _gaussians(n=50))
    truncated.write_bytes(truncated.read_bytes()[:-100])
    cases["trunc.ply"] = "not a readable PLY file"
    for name, message in cases.items():
        with pytest.raises(BadInputError, match=message) as exc:
            read_ply(tmp_path / name)
        assert str(exc.value).startswith(str(tmp_path / name)) and "\n" not in str(exc.value), name


def test_unusable_rows_dropped_with_one_warning(tmp_path, capsys):
    # Another tool's file: NaN, Inf, a float64 value beyond float32 and an all-zero quaternion in four rows.
    g = _gaussians(n=8, degree=1, opacity_sh=False)
    cols = {k: v.astype(np.float64) for k, v in _gsplat_columns(g, 3).items()}
    cols["x"][1] = np.nan
    cols["f_rest_4"][3] = -np.inf
    cols["opacity"][5] = 1e300  # inf once stored as float32
    for i in range(4):
        cols[f"rot_{i}"][6] = 0.0
    back = read_ply(_foreign_ply(tmp_path / "scene.ply", cols, dtype="<f8"))
    err = capsys.readouterr().err
    assert err.count("warning:") == 1
    assert f"{tmp_path / 'scene.ply'}: dropped 4 of 8 Gaussians with non-finite values or zero quaternions" in err
    keep = torch.tensor([True, False, True, False, True, False, False, True])
    _assert_same(Gaussians(g.means, g.quats, g.log_scales, g.opacity_logits, g.sh).subset(keep), back)


def test_only_unusable_rows_is_bad_input(tmp_path, capsys):
    g = _gaussians(n=3, degree=0, opacity_sh=True)
    cols = _gsplat_columns(g, 0)
    cols.update({f"opacity_sh_{i}": g.opacity_sh[:, i].numpy() for i in range(9)})
    cols["opacity_sh_8"][:] = np.nan  # the view-dependent opacity is read too, so it is checked too
    with pytest.raises(BadInputError, match="no usable Gaussian: all 3 have non-finite values") as exc:
        read_ply(_foreign_ply(tmp_path / "nan.ply", cols))
    assert str(exc.value).startswith(str(tmp_path / "nan.ply")) and "\n" not in str(exc.value)
    assert len(read_ply(tmp_path / "nan.ply", allow_empty=True)) == 0


def test_an_understated_vertex_count_is_reported(tmp_path, capsys):
    g = _gaussians(n=5, degree=0, opacity_sh=False)
    path = write_ply(tmp_path / "g.ply", g)
    data = path.read_bytes()
    short = tmp_path / "short.ply"
    short.write_bytes(data.replace(b"element vertex 5\n", b"element vertex 3\n", 1))
    assert len(read_ply(short)) == 3
    err = capsys.readouterr().err
    assert f"{short}: " in err and "after the 3 vertices its header announces are not read" in err
    read_ply(path)
    assert "not read" not in capsys.readouterr().err  # an exact file: nothing to say


# ===================================================== our own PLY reader and writer (plyfile is a test-only reader)
def _fixed_gaussians(n, degree, opacity_sh):
    """Values that do not depend on a random generator, so that a file's bytes can be pinned by a digest."""
    v = torch.arange(n * 100, dtype=torch.float32).reshape(n, 100) / 8 - 3
    return Gaussians(
        means=v[:, :3], quats=v[:, 3:7] + 0.5, log_scales=v[:, 7:10] - 4, opacity_logits=v[:, 10],
        sh=v[:, 11 : 11 + 3 * (degree + 1) ** 2].reshape(n, (degree + 1) ** 2, 3),
        opacity_sh=v[:, 60:69] if opacity_sh else None,
        metadata={"producer": "test", "views": ["a.png", "\u00e9.png"], "x": 0.1},
    )  # fmt: skip


#: sha256 of these files as written by the plyfile-based writer that 2xplat used before issue 16.
@pytest.mark.parametrize(
    "n, degree, opacity_sh, layout, digest",
    [
        (5, 1, True, "inria", "8ed014e284b77b002db6335c07d24a6358cca4d615434fcda93ce9331dbe9906"),
        (3, 2, False, "compact", "44a8d2d09e1a7435ad3217d83de59656a4de832ccfb349fca149029a506b744c"),
        (0, 0, False, "inria", "e56038c2d307c920d0f8c06af010cf60f8def23c67578f65d6d414d7a05ffcba"),
    ],
)
def test_written_bytes_are_those_of_the_former_plyfile_writer(tmp_path, n, degree, opacity_sh, layout, digest):
    path = write_ply(tmp_path / "g.ply", _fixed_gaussians(n, degree, opacity_sh), layout=layout)
    assert hashlib.sha256(path.read_bytes()).hexdigest() == digest


@pytest.mark.parametrize("n", [0, 1, 7])
@pytest.mark.parametrize("degree, opacity_sh, layout", [(0, False, "inria"), (1, True, "inria"), (2, False, "compact"),
                                                        (3, True, "compact")])  # fmt: skip
def test_plyfile_writes_the_same_bytes_for_the_same_content(tmp_path, n, degree, opacity_sh, layout):
    ours = write_ply(tmp_path / "ours.ply", _gaussians(n=n, degree=degree, opacity_sh=opacity_sh), layout=layout)
    ply = PlyData.read(str(ours))
    theirs = tmp_path / "theirs.ply"
    PlyData([PlyElement.describe(np.array(ply["vertex"].data), "vertex")], byte_order="<",
            comments=ply.comments).write(str(theirs))  # fmt: skip
    assert ply.comments[0] == f"2xplat sh_degree {degree}" and ply.comments[1].startswith("2xplat metadata {")
    assert ours.read_bytes() == theirs.read_bytes()


def _encodings(tmp_path, path):
    """The Gaussians of ``path`` as plyfile writes them in other encodings and beside other elements."""
    ply = PlyData.read(str(path))
    v = np.array(ply["vertex"].data)
    n = len(v)
    faces = np.empty(3, dtype=[("vertex_indices", "O"), ("flag", "u1")])
    faces["vertex_indices"] = [np.array([0, 1, 2], "i4"), np.array([1, 2, 3], "i4"), np.array([0, 1, 2, 3], "i4")]
    faces["flag"] = [1, 2, 3]
    face = PlyElement.describe(faces, "face", len_types={"vertex_indices": "u1"}, val_types={"vertex_indices": "i4"})
    mixed = np.empty(n, dtype=[(k, "<f8") for k in v.dtype.names] + [("red", "u1"), ("label", "<i4"), ("w", "<u2")])
    for k in v.dtype.names:
        mixed[k] = v[k]
    mixed["red"], mixed["label"], mixed["w"] = 200, -7, 60000
    cases = {
        "big_endian": ([PlyElement.describe(v, "vertex")], {"byte_order": ">"}),
        "ascii": ([PlyElement.describe(v, "vertex")], {"text": True}),
        "faces_after": ([PlyElement.describe(v, "vertex"), face], {"byte_order": "<"}),
        "faces_before_big_endian": ([face, PlyElement.describe(v, "vertex")], {"byte_order": ">"}),
        "faces_ascii": ([PlyElement.describe(v, "vertex"), face], {"text": True}),
        "double_uchar_int_ushort": ([PlyElement.describe(mixed, "vertex")], {"byte_order": "<", "obj_info": ["x y"]}),
    }
    out = {}
    for name, (elements, options) in cases.items():
        out[name] = tmp_path / f"{name}.ply"
        PlyData(elements, comments=ply.comments, **options).write(str(out[name]))
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    for newline in (b"\r\n", b"\r"):
        out[f"header_lines_{newline!r}"] = tmp_path / f"nl{len(newline)}.ply"
        out[f"header_lines_{newline!r}"].write_bytes(raw[:end].replace(b"\n", newline) + raw[end:])
    out["ascii_crlf"] = tmp_path / "ascii_crlf.ply"
    out["ascii_crlf"].write_bytes(out["ascii"].read_bytes().replace(b"\n", b"\r\n"))
    return out


@pytest.mark.parametrize("degree, opacity_sh", [(0, False), (1, True), (3, True)])
def test_reads_what_plyfile_reads_in_every_encoding(tmp_path, degree, opacity_sh):
    g = _gaussians(n=6, degree=degree, opacity_sh=opacity_sh)
    path = write_ply(tmp_path / "g.ply", g, layout="compact")
    for name, variant in _encodings(tmp_path, path).items():
        back = read_ply(variant)
        assert back.sh_degree == degree, name
        _assert_same(g, back)


def test_reads_every_scalar_type_as_float32(tmp_path):
    codes = {"uchar": "u1", "char": "i1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
             "float": "<f4", "double": "<f8", "uint8": "u1", "int8": "i1", "int16": "<i2", "uint16": "<u2",
             "int32": "<i4", "uint32": "<u4", "float32": "<f4", "float64": "<f8"}  # fmt: skip
    names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1",
             "rot_2", "rot_3"]  # fmt: skip
    expected = torch.tensor([[i + 1 for i in range(14)], [100 + i for i in range(14)]], dtype=torch.float32)
    for shift in (0, 14):  # every PLY type name once at least
        types = [list(codes)[(i + shift) % len(codes)] for i in range(14)]
        data = np.empty(2, dtype=[(k, codes[t]) for k, t in zip(names, types)])
        for i, k in enumerate(names):
            data[k] = [i + 1, 100 + i]
        header = ["ply", "format binary_little_endian 1.0", "element vertex 2",
                  *(f"property {t} {k}" for k, t in zip(names, types)), "end_header"]  # fmt: skip
        path = tmp_path / "types.ply"
        path.write_bytes("\n".join(header).encode() + b"\n" + data.tobytes())
        back = read_ply(path)
        assert torch.equal(torch.cat([back.means, back.sh[:, 0], back.opacity_logits[:, None], back.log_scales,
                                      back.quats], dim=1), expected), types  # fmt: skip


def test_unreadable_ply_files_are_one_line_bad_input(tmp_path):
    good = write_ply(tmp_path / "good.ply", _gaussians(n=4, degree=0, opacity_sh=False))
    raw = good.read_bytes()
    variants = _encodings(tmp_path, good)
    ascii_raw, faces_raw = variants["ascii"].read_bytes(), variants["faces_after"].read_bytes()
    lines = ascii_raw.split(b"\n")
    broken = {
        "empty": b"",
        "not ply": b"plx\n" + raw[4:],
        "no end_header": raw[: raw.index(b"end_header")],
        "end_header with a space": raw.replace(b"end_header\n", b"end_header \n"),
        "no format line": raw.replace(b"format binary_little_endian 1.0\n", b""),
        "format 2.0": raw.replace(b"binary_little_endian 1.0", b"binary_little_endian 2.0"),
        "unknown format": raw.replace(b"binary_little_endian", b"binary_middle_endian"),
        "non-ASCII header": raw.replace(b"2xplat sh_degree", "2xpl\u00e4t sh_degree".encode()),
        "negative count": raw.replace(b"element vertex 4", b"element vertex -4"),
        "count not a number": raw.replace(b"element vertex 4", b"element vertex four"),
        "count too large": raw.replace(b"element vertex 4", b"element vertex 5"),
        "truncated rows": raw[:-1],
        "unknown type": raw.replace(b"property float nx", b"property float128 nx"),
        "property before element": raw.replace(b"element vertex 4\n", b"property float q\nelement vertex 4\n"),
        "two properties of one name": raw.replace(b"property float nx", b"property float x"),
        "two vertex elements": raw.replace(b"end_header", b"element vertex 0\nend_header"),
        "truncated list element": faces_raw[:-2],
        "ascii rows missing": b"\n".join(lines[:-2]) + b"\n",
        "ascii value too many": b"\n".join(lines[:-2] + [lines[-2] + b" 1", b""]),
        "ascii value missing": b"\n".join(lines[:-2] + [lines[-2].rsplit(b" ", 1)[0], b""]),
        "ascii malformed number": b"\n".join(lines[:-2] + [lines[-2].rsplit(b" ", 1)[0] + b" 1.2.3", b""]),
        "ascii non-ASCII data": ascii_raw[:-3] + "\u00e9\n".encode(),
    }
    mixed = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty uchar red\nproperty int i\nend_header\n"
    broken["ascii uchar 256"] = mixed + b"256 1\n"
    broken["ascii int 1.5"] = mixed + b"1 1.5\n"
    for name, data in broken.items():
        path = tmp_path / "broken.ply"
        path.write_bytes(data)
        with pytest.raises(BadInputError, match="not a readable PLY file") as exc:
            read_ply(path)
        assert str(exc.value).startswith(f"{path}: ") and "\n" not in str(exc.value), name


def test_a_list_where_a_number_belongs_is_bad_input(tmp_path):
    good = write_ply(tmp_path / "good.ply", _gaussians(n=2, degree=0, opacity_sh=False))
    v = np.array(PlyData.read(str(good))["vertex"].data)
    data = np.empty(2, dtype=[(k, "O" if k == "opacity" else "<f4") for k in v.dtype.names])
    for k in v.dtype.names:
        data[k] = [np.array([x], "<f4") for x in v[k]] if k == "opacity" else v[k]
    PlyData([PlyElement.describe(data, "vertex")]).write(str(tmp_path / "list.ply"))
    with pytest.raises(BadInputError, match="vertex property opacity is a list"):
        read_ply(tmp_path / "list.ply")
