"""matplotlib plots of a result (the ``plots`` extra: ``pip install stocs_pin[plots]``).

Each function returns a ``matplotlib.figure.Figure`` built without pyplot (no global
state, any backend; a notebook shows it inline), and :func:`write_plots` saves them all as
PNG. matplotlib is imported only when a plot is made.

- :func:`plot_forces`: total environment force and total robot force per step, N, with the
  object's weight for reference (quasi-static: their sum balances it).
- :func:`plot_clearance`: the whole cloud's smallest signed distance to the environment
  per step (clearance, mm) and its penetration ``max(0, -clearance)``.
- :func:`plot_index_points`: index points per time step, one line per outer iteration
  (the paper's Fig. 4 style: how the oracle grows the index sets).
- :func:`plot_convergence`: per QP of the inner SQP, the largest scaled constraint
  violation before the step and the step norm, outer iterations marked.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

__all__ = ["plot_clearance", "plot_convergence", "plot_forces", "plot_index_points", "write_plots"]


def _figure(width=6.4, height=3.6):
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("plots need matplotlib: pip install 'stocs_pin[plots]'") from exc
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    return fig, fig.add_subplot(1, 1, 1)


def _times(result, dt: float | None):
    n = len(result.pose_array)
    return (np.arange(n) * dt, "time (s)") if dt else (np.arange(n), "time step")


def plot_forces(result, task=None):
    """Magnitude of the total environment force and of the total robot force on the object
    per step, N (and the object's weight m |g| when ``task`` is given)."""
    fig, ax = _figure()
    t, label = _times(result, task.problem.dt if task is not None else None)
    env = np.array([np.linalg.norm(f.sum(axis=0)) if len(f) else 0.0 for f in result.contact_forces])
    ax.plot(t, env, "o-", color="tab:green", label="environment, |sum f|")
    if result.robot_forces.shape[1]:
        robot = np.linalg.norm(result.robot_forces.sum(axis=1), axis=1)
        ax.plot(t, robot, "s-", color="tab:red", label="robot, |sum u|")
    if task is not None:
        weight = task.problem.body.mass * np.linalg.norm(task.problem.gravity)
        ax.axhline(weight, color="0.4", ls="--", lw=1, label=f"weight m|g| = {weight:.3g} N")
    ax.set_xlabel(label)
    ax.set_ylabel("force (N)")
    ax.set_title("contact forces on the object")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return fig


def clearance_per_step(result, task) -> np.ndarray:
    """Smallest signed distance of the solver's whole cloud (the task's, with the result's
    refined points) at each step's pose, m."""
    R = np.array([p.rotation for p in result.poses])
    x = result.pose_array[:, :3]
    cloud = result.solver_cloud(task.points)
    world = np.einsum("tij,nj->tni", R, cloud) + x[:, None, :]
    phi = task.problem.environment.distance(world.reshape(-1, 3)).reshape(len(x), -1)
    return phi.min(axis=1)


def plot_clearance(result, task, penetration_tolerance: float = 1e-3):
    """Per step, the whole cloud's clearance (smallest signed distance) and penetration,
    mm, with the penetration tolerance."""
    fig, ax = _figure()
    t, label = _times(result, task.problem.dt)
    clearance = clearance_per_step(result, task)
    ax.plot(t, 1e3 * clearance, "o-", color="tab:blue", label="clearance min phi")
    ax.plot(t, 1e3 * np.maximum(0.0, -clearance), "v-", color="tab:orange", label="penetration max(0, -phi)")
    ax.axhline(1e3 * penetration_tolerance, color="tab:orange", ls=":", lw=1,
               label=f"tolerance {1e3 * penetration_tolerance:g} mm")
    ax.axhline(0.0, color="0.3", lw=0.8)
    ax.set_xlabel(label)
    ax.set_ylabel("mm")
    ax.set_title(f"whole cloud ({task.n_points} points) vs environment")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return fig


def plot_index_points(result, title: str | None = None):
    """Index points per time step after each outer iteration's oracle call."""
    fig, ax = _figure()
    n_iter = len(result.index_history)
    for k, sets in enumerate(result.index_history, start=1):
        counts = [len(s) for s in sets]
        ax.plot(np.arange(len(counts)), counts, "o-", ms=3, label=f"iteration {k}",
                color=_colormap(k, n_iter))
    from matplotlib.ticker import MaxNLocator

    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("time step")
    ax.set_ylabel("index points")
    ax.set_title(title or f"index points per step ({n_iter} outer iterations)")
    ax.grid(alpha=0.3)
    if n_iter <= 12:
        ax.legend(loc="best", fontsize=8)
    return fig


def _colormap(k: int, n: int):
    from matplotlib import colormaps

    return colormaps["viridis"](0.0 if n <= 1 else 0.9 * (k - 1) / (n - 1))


def plot_convergence(result):
    """Per QP, the inner SQP's largest scaled violation (before the step) and step norm, on
    a log scale; dotted lines separate outer iterations. Needs a format /2 result."""
    fig, ax = _figure()
    qps = [q for it in result.iterations for q in it.qps]
    if not qps:
        ax.text(0.5, 0.5, "no per-QP log in this result (format /1)", ha="center", va="center",
                transform=ax.transAxes)
        return fig
    i = np.arange(1, len(qps) + 1)
    tiny = 1e-16
    violation = np.maximum([q.violation for q in qps], tiny)
    step = np.maximum([q.step_norm for q in qps], tiny)
    ax.semilogy(i, violation, "o-", ms=3, label="violation (scaled, inf-norm)")
    ax.semilogy(i, step, "s-", ms=3, label="step norm (scaled, inf-norm)")
    elastic = np.array([q.qp_mode == "elastic" for q in qps])
    if elastic.any():
        ax.semilogy(i[elastic], violation[elastic], "x", color="tab:red", label="elastic QP")
    start = 0
    for it in result.iterations[:-1]:
        start += len(it.qps)
        ax.axvline(start + 0.5, color="0.5", ls=":", lw=1)
    ax.set_xlabel("QP (all outer iterations)")
    ax.set_title(f"SQP convergence: {len(qps)} QPs, {len(result.iterations)} outer iterations")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="best", fontsize=8)
    return fig


def write_plots(result, task, folder) -> list[Path]:
    """Write every plot as PNG into ``folder`` (created): forces.png, clearance.png,
    index_points.png, convergence.png. Returns the paths."""
    from ..fileio import atomic_write

    folder = Path(folder)
    figures = {
        "forces": plot_forces(result, task),
        "clearance": plot_clearance(result, task),
        "index_points": plot_index_points(result),
        "convergence": plot_convergence(result),
    }
    paths = []
    for name, fig in figures.items():
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png")
        path = folder / f"{name}.png"
        atomic_write(path, lambda f, data=buffer.getvalue(): f.write(data))
        paths.append(path)
    return paths
