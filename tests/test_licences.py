"""Licences of every dependency (issue 16: an MIT package cannot require a GPL library).

The distributions twoxplat requires are found by walking ``Requires-Dist`` recursively from its installed metadata
(environment markers evaluated): the core install, then each extra (cuda, hub, dev; read from ``Provides-Extra``).
Each one's licence is read from ``License-Expression``, else ``License`` and the ``License ::`` classifiers. Copyleft
(GPL, AGPL; also LGPL, MPL, EPL, CDDL) and licences that cannot be recognised fail unless ``licences.toml`` at the
repository root allows them, with a reason, for the scopes where they appear; GPL/AGPL in the core install fail
even then. Packages of an extra that is not installed are listed as not installed. ``pytest -s`` prints the table.
"""

from __future__ import annotations

import ast
import fnmatch
import functools
import importlib.metadata as metadata
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]
ALLOW_LIST = REPO / "licences.toml"
#: Only the tests use these (independent PLY readers); twoxplat must never import them.
TEST_ONLY = ("plyfile", "trimesh")

PERMISSIVE, WEAK, UNKNOWN, STRONG = "permissive", "weak copyleft", "unknown", "GPL/AGPL"
_RANK = {PERMISSIVE: 0, WEAK: 1, UNKNOWN: 2, STRONG: 3}
#: SPDX identifiers of permissive licences (compared case-insensitively).
_SPDX_PERMISSIVE = {
    s.lower()
    for s in ("MIT", "MIT-0", "MIT-CMU", "BSD-1-Clause", "BSD-2-Clause", "BSD-3-Clause", "BSD-3-Clause-Clear", "0BSD",
              "ISC", "Apache-1.1", "Apache-2.0", "PSF-2.0", "Python-2.0", "Python-2.0.1", "CNRI-Python", "Zlib",
              "CC0-1.0", "BSL-1.0", "Unlicense", "HPND", "NCSA", "X11", "UPL-1.0", "Libpng", "libpng-2.0",
              "bzip2-1.0.6")
}  # fmt: skip
_SPDX_WORDS = ("AND", "OR", "WITH")
#: Free-text spellings (``License`` field, classifiers), tried in this order on the lower-cased text.
_TEXT = [
    (STRONG, r"affero|\bagpl"),
    (WEAK, r"lesser general public|library general public|\blgpl"),
    (STRONG, r"general public licen[cs]e|\bgpl"),
    (WEAK, r"mozilla public|\bmpl\b|eclipse public|\bepl\b|\bcddl\b|common development and distribution"),
    (PERMISSIVE, r"\bmit\b|\bbsd\b|apache|\bisc\b|python software foundation|\bpsf\b|\bzlib\b|public domain|"
                 r"unlicense|\bcc0\b|boost software|historical permission"),
]  # fmt: skip


# ============================================================================================= licence spellings
def _spdx_id(ident: str) -> str:
    base = re.sub(r"(-only|-or-later|\+)$", "", ident).lower()
    if base in _SPDX_PERMISSIVE:
        return PERMISSIVE
    if base.startswith(("agpl", "gpl")):
        return STRONG
    if base.startswith(("lgpl", "mpl", "epl", "cddl")):
        return WEAK
    return UNKNOWN


def spdx_category(expression: str) -> str | None:
    """The category of an SPDX licence expression (``OR``: the best alternative, ``AND``: the worst part, a GPL
    ``WITH`` an exception counts as weak copyleft), or None if ``expression`` is not one."""
    tokens = re.findall(r"[()]|[A-Za-z0-9.+:-]+", expression)
    if "".join(tokens) != re.sub(r"\s+", "", expression) or not tokens:
        return None
    at = 0

    def take() -> str:
        nonlocal at
        at += 1
        return tokens[at - 1]

    def peek() -> str | None:
        return tokens[at] if at < len(tokens) else None

    def chain(word: str, pick, operand) -> str:  # operand (word operand)*, combined with pick (min or max)
        category = operand()
        while peek() == word:
            take()
            category = pick(category, operand(), key=_RANK.get)
        return category

    def either() -> str:
        return chain("OR", min, both)

    def both() -> str:
        return chain("AND", max, one)

    def one() -> str:
        token = take()
        if token == "(":
            category = either()
            if take() != ")":
                raise ValueError(expression)
            return category
        if token in _SPDX_WORDS or token == ")":
            raise ValueError(expression)
        category = _spdx_id(token)
        if peek() == "WITH":
            take(), take()
            category = WEAK if category == STRONG else category
        return category

    try:
        category = either()
    except (ValueError, IndexError):
        return None
    return category if at == len(tokens) else None


def text_category(text: str) -> str:
    """The category of a free-text licence name (an SPDX expression, a classifier's last part, a short name)."""
    category = spdx_category(text)
    if category not in (None, UNKNOWN):
        return category
    lowered = text.lower()
    return next((category for category, pattern in _TEXT if re.search(pattern, lowered)), UNKNOWN)


def read_licence(dist: metadata.Distribution) -> tuple[str, str]:
    """``(licence as shown, category)``: ``License-Expression`` if there is one (PEP 639), else the worst category
    among the first line of ``License`` and the ``License ::`` classifiers that can be recognised."""
    md = dist.metadata
    expression = (md.get("License-Expression") or "").strip()
    if expression:
        return expression, spdx_category(expression) or UNKNOWN
    license_field = next((line.strip() for line in (md.get("License") or "").splitlines() if line.strip()), "")
    classifiers = [c.split("::")[-1].strip() for c in md.get_all("Classifier") or [] if c.startswith("License ::")]
    classifiers = [c for c in classifiers if c != "OSI Approved"]
    known = [c for c in map(text_category, [license_field, *classifiers]) if c != UNKNOWN]
    category = max(known, key=_RANK.get) if known else UNKNOWN
    if license_field and text_category(license_field) != UNKNOWN:
        return license_field, category
    return " / ".join(classifiers) or license_field or "(none)", category


# ===================================================================================== the dependency inventory
def _requirements(dist: metadata.Distribution, extras: set[str]) -> list[Requirement]:
    """``dist``'s requirements whose markers hold here for one of ``extras`` (``""``: no extra)."""
    requirements = [Requirement(text) for text in dist.requires or []]
    return [r for r in requirements if r.marker is None or any(r.marker.evaluate({"extra": e}) for e in extras)]


def _closure(requirements: list[Requirement]) -> dict[str, metadata.Distribution | None]:
    """Every distribution reachable from ``requirements`` (None: not installed), by normalised name."""
    found: dict[str, metadata.Distribution | None] = {}
    walked: set[tuple[str, str]] = set()
    todo = list(requirements)
    while todo:
        requirement = todo.pop()
        name = canonicalize_name(requirement.name)
        extras = {e for e in {"", *map(canonicalize_name, requirement.extras)} if (name, e) not in walked}
        walked |= {(name, e) for e in extras}
        if name not in found:
            try:
                found[name] = metadata.distribution(requirement.name)
            except metadata.PackageNotFoundError:
                found[name] = None
        if extras and found[name] is not None:
            todo += _requirements(found[name], extras)
    return found


@dataclass
class Row:
    name: str
    dist: metadata.Distribution | None
    scopes: set[str] = field(default_factory=set)

    @functools.cached_property
    def licence(self) -> tuple[str, str]:
        return read_licence(self.dist) if self.dist else ("(not installed)", "")


def _twoxplat() -> metadata.Distribution:
    return metadata.distribution("twoxplat")


def _extras() -> list[str]:
    return _twoxplat().metadata.get_all("Provides-Extra") or []


@functools.cache
def inventory() -> dict[str, Row]:
    """Every distribution of the core install (scope ``core``) and of each extra (the extras that reach it)."""
    rows = {name: Row(name, dist, {"core"}) for name, dist in _closure(_requirements(_twoxplat(), {""})).items()}
    for extra in _extras():
        for name, dist in _closure(_requirements(_twoxplat(), {extra})).items():
            if "core" not in rows.setdefault(name, Row(name, dist)).scopes:
                rows[name].scopes.add(extra)
    return dict(sorted(rows.items(), key=lambda kv: (kv[1].scopes != {"core"}, sorted(kv[1].scopes), kv[0])))


@functools.cache
def allow_list() -> dict[str, dict]:
    return tomllib.loads(ALLOW_LIST.read_text())


def _entry(name: str) -> dict | None:
    return next((e for key, e in allow_list().items() if fnmatch.fnmatchcase(name, canonicalize_name(key))), None)


def problems(row: Row) -> list[str]:
    """What is wrong with ``row``'s licence given the allow-list (nothing for a permissive one)."""
    if row.dist is None:
        return [f"{row.name}: required by the core install but not installed"] if "core" in row.scopes else []
    (licence, category), entry = row.licence, _entry(row.name)
    what = f"{row.name} {row.dist.version} ({', '.join(sorted(row.scopes))}): {category} licence {licence!r}"
    if category == STRONG and "core" in row.scopes:
        return [f"{what} in the core install: never allowed, allow-list or not"]
    out = []
    if entry and "licence" in entry and entry["licence"] != licence:
        out.append(f"{what}, but {ALLOW_LIST.name} allows {entry['licence']!r}: review its entry")
    if category == PERMISSIVE:
        return out
    if entry is None:
        return [*out, f"{what} is not in {ALLOW_LIST.name}"]
    if row.scopes - set(entry["scopes"]):
        out.append(f"{what}: {ALLOW_LIST.name} allows it only in {', '.join(entry['scopes'])}")
    return out


def licence_table() -> str:
    rows = [("package", "version", "licence", "kind", "scope", "allow-list")]
    for row in inventory().values():
        licence, category = row.licence
        rows.append((row.name, row.dist.version if row.dist else "-", licence[:64], category or "-",
                     ", ".join(sorted(row.scopes)), "yes" if _entry(row.name) and row.dist else ""))  # fmt: skip
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows)


# ========================================================================================================= tests
def test_installed_metadata_is_that_of_pyproject():
    """The check reads the installed metadata: it must be that of this checkout's pyproject.toml."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]

    def key(requirement: Requirement) -> tuple[str, frozenset[str]]:
        return canonicalize_name(requirement.name), frozenset(str(s) for s in requirement.specifier)

    declared = {"": {key(Requirement(r)) for r in project["dependencies"]}}
    for extra, requirements in project.get("optional-dependencies", {}).items():
        declared[canonicalize_name(extra)] = declared[""] | {key(Requirement(r)) for r in requirements}
    installed = {extra: set(map(key, _requirements(_twoxplat(), {extra}))) for extra in ["", *_extras()]}
    assert installed == declared, (
        f"the installed metadata of twoxplat ({getattr(_twoxplat(), '_path', '?')}) is not that of pyproject.toml: "
        'reinstall (pip install --no-deps -e ".[dev]")'
    )


def test_every_dependency_has_an_allowed_licence():
    table = licence_table()
    print(f"\nDependency licences (allow-list: {ALLOW_LIST.name})\n{table}")
    assert "twoxplat" not in inventory() and {"torch", "numpy"} <= set(inventory())
    found = [p for row in inventory().values() for p in problems(row)]
    assert not found, "\n".join(found) + f"\n\n{table}"


def test_the_core_install_has_no_gpl():
    core = {name: row.licence for name, row in inventory().items() if "core" in row.scopes and row.dist}
    assert [f"{name}: {licence}" for name, (licence, category) in core.items() if category == STRONG] == []
    assert not {canonicalize_name(n) for n in TEST_ONLY} & set(core), "test-only readers are in the core install"


def test_test_only_readers_are_in_the_dev_extra_only():
    core = {canonicalize_name(r.name) for r in _requirements(_twoxplat(), {""})}
    dev = {canonicalize_name(r.name) for r in _requirements(_twoxplat(), {"dev"})}
    for name in TEST_ONLY:
        assert name not in core and name in dev, name


def test_allow_list_entries_are_complete():
    scopes = {"core", *_extras()}
    assert allow_list()["plyfile"]["scopes"] == ["dev"]
    for key, entry in allow_list().items():
        assert isinstance(entry, dict) and set(entry) <= {"scopes", "reason", "licence"}, key
        assert str(entry.get("reason", "")).strip(), f"{key}: no reason"
        assert entry.get("scopes") and set(entry["scopes"]) <= scopes, f"{key}: scopes {entry.get('scopes')}"


@pytest.mark.parametrize(
    "text, category",
    [
        ("MIT", PERMISSIVE), ("The MIT License (MIT)", PERMISSIVE), ("MIT-CMU", PERMISSIVE),
        ("BSD License", PERMISSIVE), ("BSD", PERMISSIVE), ("BSD-3-Clause", PERMISSIVE), ("3-clause BSD", PERMISSIVE),
        ("Apache 2.0", PERMISSIVE), ("Apache Software License", PERMISSIVE), ("Apache License, Version 2.0", PERMISSIVE),
        ("ISC License (ISCL)", PERMISSIVE), ("PSF-2.0", PERMISSIVE), ("Python Software Foundation License", PERMISSIVE),
        ("Apache-2.0 AND Apache-2.0 WITH LLVM-exception AND BSD-2-Clause AND BSL-1.0 AND MIT", PERMISSIVE),
        ("BSD-3-Clause AND 0BSD AND MIT AND Zlib AND CC0-1.0", PERMISSIVE), ("Apache-2.0 OR BSD-2-Clause", PERMISSIVE),
        ("MIT OR GPL-3.0-or-later", PERMISSIVE), ("(MIT OR GPL-2.0-only) AND BSD-3-Clause", PERMISSIVE),
        ("MIT AND GPL-3.0-only", STRONG), ("GPL-3.0-or-later", STRONG), ("GPLv3", STRONG),
        ("GNU GENERAL PUBLIC LICENSE", STRONG), ("GNU General Public License v3 or later (GPLv3+)", STRONG),
        ("GNU Affero General Public License v3", STRONG), ("AGPL-3.0-only", STRONG),
        ("GNU Lesser General Public License v2 or later (LGPLv2+)", WEAK), ("LGPL-2.1-or-later", WEAK),
        ("GNU Library or Lesser General Public License (LGPL)", WEAK), ("GPL-3.0-or-later WITH GCC-exception-3.1", WEAK),
        ("Mozilla Public License 2.0 (MPL 2.0)", WEAK), ("MPL-2.0 AND MIT", WEAK),
        ("Other/Proprietary License", UNKNOWN), ("LicenseRef-Proprietary", UNKNOWN), ("see LICENSE.txt", UNKNOWN),
        ("Copyright (c) 2001-2002 Enthought, Inc. 2003, SciPy Developers.", UNKNOWN), ("", UNKNOWN),
    ],
)  # fmt: skip
def test_licence_spellings_are_normalized(text, category):
    assert text_category(text) == category


class _FakeDist(metadata.Distribution):
    """A distribution made of metadata lines, for the tests of the check itself."""

    def __init__(self, lines: list[str], name: str = "x"):
        self.text = "\n".join(["Metadata-Version: 2.4", f"Name: {name}", "Version: 1", *lines]) + "\n"

    def read_text(self, filename):
        return self.text if filename in ("METADATA", "PKG-INFO") else None

    def locate_file(self, path):
        return Path(path)


_GPL_CLASSIFIER = "Classifier: License :: OSI Approved :: GNU General Public License v3 or later (GPLv3+)"


def test_a_licence_is_read_from_every_metadata_field():
    assert read_licence(_FakeDist(["License-Expression: MIT"])) == ("MIT", PERMISSIVE)
    assert read_licence(_FakeDist(["License: GNU GENERAL PUBLIC LICENSE", _GPL_CLASSIFIER])) == (
        "GNU GENERAL PUBLIC LICENSE", STRONG)  # fmt: skip
    bsd = "Classifier: License :: OSI Approved :: BSD License"
    assert read_licence(_FakeDist(["License: Copyright (c) SciPy", bsd])) == ("BSD License", PERMISSIVE)
    assert read_licence(_FakeDist(["License: MIT", _GPL_CLASSIFIER])) == ("MIT", STRONG)  # conflict: the worst
    assert read_licence(_FakeDist(["Classifier: License :: OSI Approved"])) == ("(none)", UNKNOWN)


def test_the_check_fails_where_it_should(monkeypatch):
    allowed = {
        "gpl-dev": {"scopes": ["dev"], "reason": "r"},
        "gpl-core": {"scopes": ["core"], "reason": "an entry cannot allow GPL in the core install"},
        "lgpl": {"scopes": ["hub"], "reason": "r", "licence": "LGPL-2.1-only"},
        "vendor-*": {"scopes": ["core"], "reason": "r"},
    }
    monkeypatch.setitem(globals(), "allow_list", lambda: allowed)

    def check(name, lines, *scopes):
        return problems(Row(name, _FakeDist(lines, name), set(scopes)))

    gpl = ["License-Expression: GPL-3.0-only"]
    assert check("gpl-dev", gpl, "dev") == []
    assert "allows it only in dev" in check("gpl-dev", gpl, "dev", "hub")[0]
    assert "never allowed" in check("gpl-core", gpl, "core")[0]
    assert "not in licences.toml" in check("other", gpl, "dev")[0]
    assert "not in licences.toml" in check("other", ["License: all rights reserved"], "dev")[0]
    assert check("lgpl", ["License-Expression: LGPL-2.1-only"], "hub") == []
    assert "review its entry" in check("lgpl", ["License-Expression: LGPL-3.0-only"], "hub")[0]
    assert check("vendor-lib", ["Classifier: License :: Other/Proprietary License"], "core") == []
    assert check("mit", ["License-Expression: MIT"], "core") == []
    assert "not installed" in problems(Row("gone", None, {"core"}))[0] and problems(Row("gone", None, {"hub"})) == []


def test_twoxplat_never_imports_the_test_only_readers():
    """plyfile is GPL-3.0 and trimesh unneeded: both are test-time readers in the dev extra, never imported by the
    package (not even lazily, nor through importlib)."""
    found = []
    for path in sorted((REPO / "twoxplat").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
                "import_module", "__import__"):  # fmt: skip
                names = [a.value for a in node.args[:1] if isinstance(a, ast.Constant) and isinstance(a.value, str)]
            else:
                continue
            found += [f"{path.relative_to(REPO)}:{node.lineno} {n}" for n in names if n.split(".")[0] in TEST_ONLY]
    assert found == []
