#!/usr/bin/env python3
"""Reproduce the paper's Table I and Table II (also ``stocs-pin bench``).

    python tools/bench_paper.py [--models DIR] [--out DIR] [--tasks a,b] [--oracles LIST|all]
                                [--table I|II|both] [--loops stocs_pin,paper | --paper-loop]
                                [--points paper|resolution] [--jobs N] [--time-limit S]
                                [--resume] [--quick] [-q | -v]

See :mod:`stocs_pin.bench` for the columns, the output files and the exit codes.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Run from a checkout without installing: import this repository's stocs_pin.
sys.path.insert(0, str(ROOT))

from stocs_pin.bench import bench_main  # noqa: E402

if __name__ == "__main__":
    sys.exit(bench_main())
