"""The per-user cache folder (``$XDG_CACHE_HOME/twoxplat``, else ``~/.cache/twoxplat``) and its small JSON files.

Everything here is a cache: a file that cannot be read or written only makes the next run slower, never wrong.
"""

from __future__ import annotations

import json
import os
from pathlib import Path


def cache_dir(*parts: str) -> Path:
    """``$XDG_CACHE_HOME/twoxplat/<parts...>`` (not created)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base, "twoxplat", *parts)


def read_json(name: str) -> dict:
    """The dict stored in the cache file ``name``; empty when it is missing, unreadable or not a JSON object."""
    try:
        data = json.loads(cache_dir(name).read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def write_json(name: str, data: dict) -> None:
    """Replace the cache file ``name`` with ``data`` (temporary file, then rename); failures are ignored."""
    path = cache_dir(name)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        tmp.write_text(json.dumps(data, indent=0))
        os.replace(tmp, path)
    except OSError:
        pass
