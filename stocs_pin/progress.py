"""Progress bars for long runs, on a terminal only.

We use **tqdm** (not rich): it is one small pure-Python dependency with no dependencies of
its own, it draws on stderr so stdout stays clean for results and pipes, it appears only
after a delay (so sub-second solves print nothing extra), it prints ETA and rate without
configuration, and it has a notebook front end. rich would bring a full terminal-rendering
stack for what is one line of text.

A bar is shown only when stderr is a terminal (``isatty``) and ``TERM`` is not ``dumb``:
logs, pipes and CI stay plain text. ``STOCS_PIN_PROGRESS=0`` turns bars off, ``=1`` forces
them on (for a terminal that does not report itself).
"""

from __future__ import annotations

import os
import sys

__all__ = ["SolveProgress", "bar", "on_terminal", "write"]

#: Seconds before a bar appears: shorter runs print nothing extra.
DELAY = 2.0


def on_terminal(stream=None) -> bool:
    """Whether progress bars should be drawn on ``stream`` (default stderr)."""
    forced = os.environ.get("STOCS_PIN_PROGRESS")
    if forced in ("0", "1"):
        return forced == "1"
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty()) and os.environ.get("TERM") != "dumb"


def bar(total: int | None = None, desc: str = "", unit: str = "it", *, enabled: bool | None = None,
        delay: float = DELAY, leave: bool = False):
    """A tqdm bar on stderr, disabled (a no-op with the same methods) off a terminal."""
    from tqdm import tqdm  # the plain one: off a terminal (a notebook) no bar is drawn anyway

    show = on_terminal() if enabled is None else bool(enabled)
    return tqdm(total=total, desc=desc, unit=unit, disable=not show, delay=delay, leave=leave,
                file=sys.stderr, dynamic_ncols=True)


def write(text: str, progress=None) -> None:
    """Print a line to stdout without breaking an active bar."""
    if progress is not None and not progress.disable:
        progress.write(text, file=sys.stdout)
    else:
        print(text, flush=True)


class SolveProgress:
    """The ``progress`` hook of :func:`stocs_pin.stocs.solve`: one tick per outer
    iteration (out of the iteration cap), with the last iteration's QPs, index points per
    step and whole-cloud penetration. Use as a context manager so the bar is closed."""

    def __init__(self, desc: str = "STOCS", enabled: bool | None = None):
        self.bar = bar(None, desc, "outer it", enabled=enabled)

    def __call__(self, log, max_outer_iterations: int) -> None:
        if self.bar.total != max_outer_iterations:
            self.bar.total = max_outer_iterations
        self.bar.set_postfix_str(f"QPs {log.sqp_iterations}, idx/step {log.index_points:.1f}, "
                                 f"penetration {log.penetration:.1e} m", refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()

    def __enter__(self) -> SolveProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
