"""Atomic file writes: nothing half-written is ever left under the final name."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def atomic_write(path: str | os.PathLike, writer) -> None:
    """Call ``writer(binary_file)`` on a temporary file beside ``path``, then rename it.

    ``os.replace`` is atomic on POSIX, so readers see either the old file or the new one.
    The file gets the permissions of an ordinary ``open(path, "w")`` (0666 less the
    umask), not ``mkstemp``'s private 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        with os.fdopen(fd, "wb") as f:
            writer(f)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def pair_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(stem.npz, stem.json)`` for a stem or either file of the pair."""
    base = Path(path)
    if base.suffix in (".npz", ".json"):
        base = base.with_suffix("")
    return base.with_suffix(".npz"), base.with_suffix(".json")


def save_pair(path: str | os.PathLike, arrays: dict, summary: dict) -> tuple[Path, Path]:
    """Write ``arrays`` to ``stem.npz`` and ``summary`` to ``stem.json``, each atomically,
    without pickle; returns the two paths."""
    import json

    import numpy as np

    npz_path, json_path = pair_paths(path)
    atomic_write(npz_path, lambda f: np.savez(f, **arrays))
    atomic_write(json_path, lambda f: f.write(json.dumps(summary, indent=2).encode()))
    return npz_path, json_path


def load_pair(path: str | os.PathLike, what: str, formats) -> tuple[dict, dict, Path, Path]:
    """Read a pair written by :func:`save_pair`: ``(summary, arrays, npz_path, json_path)``.

    ``what`` names the kind of file in messages ("result", "arm plan"); ``formats`` are the
    accepted values of the summary's ``format`` key. A missing file is FileNotFoundError;
    invalid JSON, another format or an unreadable archive is ValueError naming the file.
    """
    import json
    import zipfile

    import numpy as np

    npz_path, json_path = pair_paths(path)
    for p in (npz_path, json_path):
        if not p.is_file():
            raise FileNotFoundError(f"{what} file {p} does not exist")
    try:
        summary = json.loads(json_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{json_path}: not valid JSON ({exc})") from exc
    if not isinstance(summary, dict):
        raise ValueError(f"{json_path}: must hold a JSON object, got {type(summary).__name__}")
    formats = tuple(formats)
    if summary.get("format") not in formats:
        expected = repr(formats[0]) if len(formats) == 1 else f"one of {list(formats)}"
        raise ValueError(f"{json_path}: key 'format' must be {expected}, got {summary.get('format')!r}")
    try:
        with np.load(npz_path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{npz_path}: not a readable {what} archive ({type(exc).__name__}: {exc})") from exc
    return summary, arrays, npz_path, json_path
