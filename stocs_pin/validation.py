"""The validation core shared by the task readers (TOML :mod:`stocs_pin.tasks`, the paper's
``tasks.json`` :mod:`stocs_pin.paper`).

Both readers check untyped parsed data (nested dicts, lists, numbers, strings) and report
errors naming the file and the key; each keeps its own way of naming a key (``[start]
position`` in TOML, ``plane_cube.task.start.position`` in JSON) and its own error class,
and shares here: what counts as a number or an array (:func:`is_number`,
:func:`array_shape`), how a wrong value is described (:func:`describe`), the "did you
mean" hint for unknown keys (:func:`did_you_mean`), and the unit-quaternion check with its
one tolerance (:func:`unit_quaternion`, :data:`QUATERNION_TOLERANCE`).
"""

from __future__ import annotations

import difflib
import json
from collections.abc import Iterable
from typing import Any

import numpy as np

__all__ = [
    "QUATERNION_TOLERANCE",
    "array_shape",
    "describe",
    "did_you_mean",
    "is_number",
    "unit_quaternion",
]

#: Tolerance on ``| ||q|| - 1 |`` of a quaternion read from a file (it is normalised after
#: the check). Files round to 8 digits (the paper's ``tasks.json`` has norms up to 1.2e-6
#: from 1), so 1e-5 accepts rounding and still rejects a typo or an unnormalised quaternion.
QUATERNION_TOLERANCE = 1e-5


def is_number(value: Any) -> bool:
    """An int or float, not a bool (``True`` is an ``int`` in Python)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def array_shape(value: Any) -> tuple[int, ...] | None:
    """Shape of a rectangular nested list of numbers; None otherwise (a bare number is not
    an array; ``[]`` has shape ``(0,)``)."""
    if not isinstance(value, list):
        return None
    if all(is_number(v) for v in value):
        return (len(value),)
    if not all(isinstance(v, list) for v in value):
        return None
    inner = [array_shape(v) for v in value]
    if any(s is None for s in inner) or len(set(inner)) != 1:
        return None
    return (len(value),) + inner[0]


def _toml_type(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array"
    kind = type(value).__name__
    article = "an" if kind[0] in "aeiou" else "a"
    return f"{article} {kind} ({value!r})"


def describe(value: Any, syntax: str = "toml", *, lists: bool = True) -> str:
    """A short description of a wrong ``value`` for an error message, in the words of the
    file's ``syntax``: ``"toml"`` (``a table``, ``an array``, ``a str ('x')``; with
    ``lists`` a list is shown as written) or ``"json"`` (``null``, ``a boolean``, objects and
    arrays as JSON cut at 60 characters, else ``<type> <repr>``)."""
    if syntax == "toml":
        if lists and isinstance(value, list):
            return f"{value!r}"
        return _toml_type(value)
    if syntax != "json":
        raise ValueError(f"syntax must be 'toml' or 'json', got {syntax!r}")
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (dict, list)):
        text = json.dumps(value)
        return text if len(text) <= 60 else text[:57] + "..."
    return f"{type(value).__name__} {value!r}"


def did_you_mean(key: str, allowed: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest allowed name, or ``""``."""
    hint = difflib.get_close_matches(key, sorted(allowed), n=1)
    return f" (did you mean '{hint[0]}'?)" if hint else ""


def unit_quaternion(q: np.ndarray) -> tuple[np.ndarray | None, float]:
    """``(q / ||q||, ||q||)`` if ``q`` has unit norm within :data:`QUATERNION_TOLERANCE`,
    else ``(None, ||q||)`` (the caller raises its own error naming the key). The order of
    the components is the caller's; normalising does not depend on it."""
    q = np.asarray(q, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not abs(norm - 1.0) <= QUATERNION_TOLERANCE:
        return None, norm
    return q / norm, norm
