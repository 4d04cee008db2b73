"""Screenshots of an offline scene page in headless Chromium (tests, documentation images).

Chromium is not a Python package: on Debian ``apt-get install -y chromium``. WebGL runs on
the CPU through SwiftShader: ``--enable-unsafe-swiftshader`` opts in to it (measured with
Chromium 156 here: without it WebGL still falls back to SwiftShader but logs "WebGL has
been deprecated", that automatic fallback being on its way out; ``--use-gl=swiftshader``
alone renders a blank canvas). All network access is refused (``--host-resolver-rules``),
so a page that renders proves itself self-contained. The animation time is set by the page's
``#t=SECONDS`` fragment (see :mod:`stocs_pin.viz.scene`).
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["CameraView", "find_chromium", "screenshot"]

#: Flags that work in a container without a GPU, sandbox or network.
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--enable-unsafe-swiftshader", "--hide-scrollbars",
    "--host-resolver-rules=MAP * ~NOTFOUND",
)


def find_chromium() -> str | None:
    """Path of a Chromium / Chrome executable, or None."""
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return "/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None


def screenshot(html_path, time_s: float, out_path, size=(800, 600), *, chromium: str | None = None,
               timeout: float = 120.0) -> Path:
    """Render ``html_path`` paused at ``time_s`` s into the PNG ``out_path`` (``size`` = (W, H) px)."""
    chromium = chromium or find_chromium()
    if chromium is None:
        raise FileNotFoundError("chromium not found (Debian: apt-get install -y chromium)")
    html_path, out_path = Path(html_path).resolve(), Path(out_path).resolve()
    with tempfile.TemporaryDirectory(prefix="stocs_pin_chromium_") as profile:
        cmd = [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}",
               "--virtual-time-budget=5000", f"--screenshot={out_path}", f"{html_path.as_uri()}#t={time_s:g}"]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0 or not out_path.is_file():
        raise RuntimeError(f"chromium failed (exit {proc.returncode}): {proc.stderr[-2000:]}")
    return out_path


class CameraView:
    """The projection of the default meshcat camera as :meth:`Scene.set_camera` places it
    (three.js ``PerspectiveCamera(75 deg vertical)`` looking from ``target + offset`` at
    ``target``, world z up), to find where a world point lands in a screenshot."""

    def __init__(self, target, offset, size=(800, 600), fov_deg: float = 75.0):
        self.target = np.asarray(target, dtype=float)
        self.eye = self.target + np.asarray(offset, dtype=float)
        self.width, self.height = size
        forward = self.target - self.eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        self.axes = np.stack([right, up, forward])  # camera x (right), y (up), depth
        self.focal = 1.0 / np.tan(np.radians(fov_deg) / 2)

    def pixel(self, point) -> tuple[np.ndarray, float]:
        """((u, v) pixel, depth m) of a world point; v grows downwards."""
        c = self.axes @ (np.asarray(point, dtype=float) - self.eye)
        aspect = self.width / self.height
        x, y = self.focal / aspect * c[0] / c[2], self.focal * c[1] / c[2]
        return np.array([(x + 1) / 2 * self.width, (1 - y) / 2 * self.height]), float(c[2])

    def radius_px(self, radius: float, depth: float) -> float:
        """Projected size of a length ``radius`` at ``depth``, px."""
        return self.focal * self.height / 2 * radius / depth
