"""``python -m stocs_pin.bench``: the same as ``stocs-pin bench``."""

import sys

from .main import bench_main

sys.exit(bench_main())
