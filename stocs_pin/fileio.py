"""Atomic file writes (nothing half-written is ever left under the final name) and the
ragged per-step arrays of result and checkpoint files."""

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
            f.flush()
            os.fsync(f.fileno())  # on disk before it takes the name (a power cut, not only a kill)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def pair_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(stem.npz, stem.json)`` for a stem or either file of the pair (a stem may hold dots:
    ``run.seed1`` gives ``run.seed1.npz``)."""
    base = Path(path)
    if base.suffix in (".npz", ".json"):
        base = base.with_suffix("")
    return base.with_name(base.name + ".npz"), base.with_name(base.name + ".json")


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
    return summary, read_archive(npz_path, f"{what} archive"), npz_path, json_path


def read_archive(path: str | os.PathLike, what: str) -> dict:
    """All arrays of a NumPy archive, read without pickle; a corrupt or truncated file is
    ValueError naming it ("PATH: not a readable WHAT (...)")."""
    import zipfile

    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable {what} ({type(exc).__name__}: {exc})") from exc


def pack_ragged(name: str, items, width: int | None = None) -> dict:
    """A list of arrays of different lengths (one per time step) as ``name_flat`` (their
    concatenation: int64, or float64 rows of ``width``) and ``name_lengths`` (int64)."""
    import numpy as np

    lengths = np.array([len(a) for a in items], dtype=np.int64)
    if width is None:
        flat = np.concatenate([np.asarray(a, dtype=np.int64) for a in items]) if items else np.zeros(0, np.int64)
    else:
        flat = np.concatenate([np.asarray(a, dtype=np.float64).reshape(-1, width) for a in items]) if items \
            else np.zeros((0, width))
    return {f"{name}_flat": flat, f"{name}_lengths": lengths}


def unpack_ragged(name: str, arrays) -> list:
    """The list of arrays that :func:`pack_ragged` stored under ``name`` in ``arrays``."""
    import numpy as np

    flat, lengths = arrays[f"{name}_flat"], arrays[f"{name}_lengths"]
    ends = np.cumsum(lengths)
    return [flat[e - n : e] for n, e in zip(lengths, ends)]


def pack_nested(name: str, groups) -> dict:
    """A list of lists of arrays (per outer iteration, per time step) as :func:`pack_ragged`
    of all arrays in order plus ``name_steps`` (int64), the length of each list."""
    import numpy as np

    out = pack_ragged(name, [a for group in groups for a in group])
    out[f"{name}_steps"] = np.array([len(group) for group in groups], dtype=np.int64)
    return out


def unpack_nested(name: str, arrays) -> list:
    """The list of lists that :func:`pack_nested` stored under ``name`` in ``arrays``."""
    import numpy as np

    flat = unpack_ragged(name, arrays)
    bounds = np.concatenate([[0], np.cumsum(arrays[f"{name}_steps"])]).astype(np.int64)
    return [flat[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
