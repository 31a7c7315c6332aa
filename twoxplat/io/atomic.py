"""Outputs that never destroy what is not ours and are never half-written.

* :func:`check_writable` runs before any work: the output must be of the right kind (a file where a file is
  written, a folder where a folder is), must not be or contain one of the command's inputs, must be writable,
  and an existing one is replaced only with ``overwrite`` and only when it holds nothing 2xplat did not write.
* :func:`atomic_path` writes into a temporary sibling (prefix :data:`TMP_PREFIX`) and renames it onto the output.
  A folder written this way gets a manifest (:data:`MANIFEST`) of the files in it, so a later ``--overwrite``
  knows which files are ours. Temporary leftovers of killed runs are removed by the next write to that output.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Iterable, Iterator

from twoxplat.errors import OutputExistsError, UsageError, bad_input

#: Every temporary file or folder of an output ``NAME`` is ``.2xplat-tmp.NAME.<pid>.<random>``, in its directory.
TMP_PREFIX = ".2xplat-tmp."
#: Written into every output folder: the relative paths of the files 2xplat wrote there.
MANIFEST = ".2xplat-manifest.json"

#: ``owned(relative_posix_path) -> bool``: whether a file in an existing output folder is one the command writes.
Owned = Callable[[str], bool]


def listing(folder: Path) -> list[str]:
    """Relative POSIX paths of every non-folder entry below ``folder`` (links are not followed), and of every empty
    folder with a trailing ``/`` (a folder someone made is theirs too, even with nothing in it yet)."""
    out = []
    for root, dirs, files in os.walk(folder):
        rel = Path(root).relative_to(folder)
        out += [(rel / f).as_posix() for f in files]
        out += [(rel / d).as_posix() for d in dirs if (Path(root) / d).is_symlink()]
        if not dirs and not files and rel != Path("."):
            out.append(rel.as_posix() + "/")
    return sorted(out)


def _manifest(folder: Path, by: str | None) -> set[str]:
    """The files the manifest of ``folder`` lists, if it was written by the same kind of output ``by``."""
    try:
        record = json.loads((folder / MANIFEST).read_text())
        return {str(n) for n in record["files"]} if record.get("by") == by else set()
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return set()


def foreign_files(folder: Path, owned: Owned | None = None, by: str | None = None) -> list[str]:
    """Files in the existing output ``folder`` that this kind of output (``by``) did not write: neither in a manifest
    of the same kind nor ``owned`` (a folder another command wrote is not ours to replace)."""
    ours = _manifest(folder, by) | {MANIFEST}
    return [f for f in listing(folder) if f not in ours and not (owned and owned(f))]


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def _writable_location(path: Path) -> None:
    """The nearest existing ancestor of ``path`` must be a folder we can create entries in (probed for real:
    read-only mounts and full disks are seen too)."""
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"{path}: {parent} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=TMP_PREFIX + "probe.", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        reason = "read-only file system" if exc.errno == errno.EROFS else (exc.strerror or str(exc))
        raise bad_input(parent, f"cannot write the output here ({reason})") from None


def check_writable(path: str | os.PathLike, overwrite: bool, *, is_dir: bool = False,
                   inputs: Iterable[str | os.PathLike | None] = (), owned: Owned | None = None,
                   by: str | None = None) -> Path:
    """Check an output before any work is done; return it as a :class:`Path`.

    Raises :class:`UsageError` (exit 2) for a folder where a file is expected or the reverse, and for an output
    that is, contains or lies inside one of ``inputs`` (when replacing it could touch them); :class:`BadInputError`
    (exit 3) when its location cannot be written; :class:`OutputExistsError` (exit 4) when it exists and
    ``overwrite`` is off (an empty folder counts as absent), or when an existing folder holds a file 2xplat did
    not write (``owned`` names the files the command itself writes, for folders made by other tools or older
    versions, e.g. a COLMAP model; ``by`` names the kind of output, so that one command's folder is not taken for
    another's: ``render -o`` a refine output is refused).
    """
    path = _normalized(path, is_dir)
    real = Path(os.path.realpath(path))
    for item in inputs:
        if item is None:
            continue
        src = Path(os.path.realpath(item))
        if _inside(src, real):
            raise UsageError(f"{path}: the output would replace the input {item}; choose another output path")
        if is_dir and src.is_dir() and _inside(real, src):  # e.g. a workspace inside the photo folder
            raise UsageError(f"{path}: lies inside the input {item}; choose an output folder outside it")
    empty_folder = is_dir and path.is_dir() and not path.is_symlink() and not any(path.iterdir())
    if (path.exists() or path.is_symlink()) and not empty_folder:
        if is_dir and not path.is_dir():
            raise UsageError(f"{path}: exists and is not a folder (this output is a folder)")
        if not is_dir and path.is_dir():
            raise UsageError(f"{path}: is a folder (this output is a file)")
        foreign = foreign_files(path, owned, by) if is_dir else []
        if foreign:  # named first: --overwrite would not help
            raise OutputExistsError(
                f"{path}: holds files this command did not write (e.g. {foreign[0]!r}; {len(foreign)} in all); "
                "--overwrite replaces only its own outputs: move them or choose another output folder")
        if not overwrite:
            raise OutputExistsError(f"{path}: output exists (pass --overwrite to replace it)")
    # A folder output is replaced as a whole: were it the current folder, the shell would be left in a deleted one.
    if is_dir and path.is_dir() and _inside(Path(os.path.realpath(os.getcwd())), real):
        raise UsageError(f"{path}: is the current folder (or holds it); run from elsewhere or name another "
                         "output folder")
    _writable_location(path)
    return path


def _normalized(path: str | os.PathLike, is_dir: bool) -> Path:
    """The output as an absolute path (``-o .`` has no name to put a temporary beside); a folder output given as a
    symbolic link is the folder it points to (the link stays, the folder's contents are replaced)."""
    path = Path(os.path.abspath(path))
    return Path(os.path.realpath(path)) if is_dir and path.is_symlink() and path.is_dir() else path


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(dest: Path) -> list[Path]:
    """Remove the temporaries of ``dest`` left by runs that no longer exist (killed mid-write); return them."""
    removed = []
    parent = dest.parent
    if not parent.is_dir():
        return removed
    # ``.2xplat-tmp.NAME.<pid>.<random>[suffix]`` or ``...<pid>.old``; anchored so that the temporaries of an output
    # named ``NAME.123`` are not read as those of ``NAME`` with pid 123
    pattern = re.compile(rf"{re.escape(TMP_PREFIX + dest.name)}\.(\d+)\.(?:old|[a-z0-9_]+{re.escape(dest.suffix)})")
    for entry in parent.glob(f"{TMP_PREFIX}{dest.name}.*"):
        match = pattern.fullmatch(entry.name)
        if match is None or int(match[1]) == os.getpid() or _pid_alive(int(match[1])):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _replace(tmp: Path, dest: Path) -> None:
    if dest.is_dir() and not dest.is_symlink():
        old = dest.with_name(f"{TMP_PREFIX}{dest.name}.{os.getpid()}.old")
        dest.rename(old)
        tmp.rename(dest)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, dest)


@contextlib.contextmanager
def atomic_path(dest: str | os.PathLike, overwrite: bool = False, is_dir: bool = False,
                owned: Owned | None = None, by: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``dest``; on success it is renamed onto ``dest``.

    ``dest`` is checked as by :func:`check_writable` (again, in case it changed while the command worked). A
    folder gets a :data:`MANIFEST` of its files (and of ``by``, the kind of output) before the rename. On an exception the temporary is removed and ``dest``
    is untouched.
    """
    dest = check_writable(dest, overwrite, is_dir=is_dir, owned=owned, by=by)
    dest.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(dest)
    prefix = f"{TMP_PREFIX}{dest.name}.{os.getpid()}."
    if is_dir:
        tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=dest.parent))
    else:
        fd, name = tempfile.mkstemp(prefix=prefix, suffix=dest.suffix, dir=dest.parent)
        os.close(fd)
        tmp = Path(name)
    # mkstemp/mkdtemp create private (0600/0700) entries; outputs get the usual umask-based permissions.
    tmp.chmod((0o777 if is_dir else 0o666) & ~_umask())
    try:
        yield tmp
        if is_dir:
            (tmp / MANIFEST).write_text(json.dumps({"by": by, "files": listing(tmp)}, indent=1) + "\n")
        _replace(tmp, dest)
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        raise
