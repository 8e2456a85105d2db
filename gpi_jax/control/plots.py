"""Figures: the map with paths, an animation of a run, value and policy slices, convergence."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from gpi_jax import problem as pb
from gpi_jax.problem import Problem

__all__ = ["plot_paths", "animate_runs", "plot_value_slice", "plot_theta_slice", "plot_convergence",
           "draw_world"]


def _plt():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_world(ax, problem: Problem, *, reference: bool = True, offset=(0.0, 0.0)) -> None:
    """Map border, obstacles and (optionally) the reference curve, shifted by ``-offset``."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Polygon, Rectangle

    ox, oy = offset
    xmin, xmax, ymin, ymax = problem.map_bounds
    ax.add_patch(Rectangle((xmin - ox, ymin - oy), xmax - xmin, ymax - ymin, fill=False, lw=1.5, ec="k"))
    for ob in problem.obstacles:
        outline = ob.outline()
        if outline is None:  # an occupancy grid: its occupied cells, image row 0 at the top
            x0, x1, y0, y1 = ob.extent
            ax.imshow(np.ma.masked_where(~ob.array, ob.array), extent=(x0 - ox, x1 - ox, y0 - oy, y1 - oy),
                      cmap=ListedColormap(["tab:red"]), alpha=0.45, interpolation="nearest", zorder=0)
            continue
        ax.add_patch(Polygon(outline - (ox, oy), closed=True, color="tab:red", alpha=0.45, lw=0))
    if reference:
        rx, ry, _ = pb.reference(problem, np.arange(problem.ref_period + 1))
        ax.plot(rx - ox, ry - oy, "--", color="0.5", lw=1, label="reference")


_LINESTYLES = ("-", "--", (0, (5, 2, 1, 2)), ":", (0, (8, 3)))


def _frame(ax, problem: Problem) -> None:
    """Equal axes over the map with a margin, labelled in metres."""
    ax.set_aspect("equal")
    xmin, xmax, ymin, ymax = problem.map_bounds
    ax.set_xlim(xmin - 0.2, xmax + 0.2)
    ax.set_ylim(ymin - 0.2, ymax + 0.2)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def plot_paths(problem: Problem, runs: Mapping[str, object], path, *, title: str = "") -> None:
    """PNG of the map with obstacles, the reference and each run's path (``runs``: name -> Rollout)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 7.8))
    draw_world(ax, problem)
    for i, (name, run) in enumerate(runs.items()):
        s = run.states
        label = f"{name}: C={run.metrics.get('C', float('nan')):.1f}, collisions={run.metrics.get('collisions', 0)}"
        # Paths that nearly coincide (the CEC and the hybrid) stay visible: each later one is
        # narrower and dashed in its own pattern over the earlier ones.
        ax.plot(s[:, 0], s[:, 1], lw=max(2.4 - 0.5 * i, 0.8), ls=_LINESTYLES[i % len(_LINESTYLES)], label=label)
        ax.plot(s[0, 0], s[0, 1], "ko", ms=4)
    _frame(ax, problem)
    # Below the map, where it covers neither the obstacles nor the paths.
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2, fontsize=8, frameon=False)
    ax.set_title(title or "closed loop on the course stream")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def animate_runs(problem: Problem, runs: Mapping[str, object], path, *, fps: int = 12, stride: int = 2) -> None:
    """Animated GIF of the runs (Pillow writer): robots, reference point and trails."""
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    fig, ax = plt.subplots(figsize=(5.5, 6.2))
    draw_world(ax, problem)
    _frame(ax, problem)
    n = max(len(r.states) for r in runs.values())
    refs = np.stack(pb.reference(problem, np.arange(n)), -1)
    (ref_dot,) = ax.plot([], [], "kx", ms=8, label="reference now")
    trails, heads = [], []
    for i, name in enumerate(runs):
        (trail,) = ax.plot([], [], lw=max(2.0 - 0.4 * i, 0.8), ls=_LINESTYLES[i % len(_LINESTYLES)], label=name)
        (head,) = ax.plot([], [], "o", ms=6, color=trail.get_color())
        trails.append(trail)
        heads.append(head)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize=7, frameon=False)
    fig.tight_layout()
    text = ax.set_title("")

    def frame(i):
        ref_dot.set_data([refs[i, 0]], [refs[i, 1]])
        for run, trail, head in zip(runs.values(), trails, heads, strict=True):
            j = min(i, len(run.states) - 1)
            trail.set_data(run.states[: j + 1, 0], run.states[: j + 1, 1])
            head.set_data([run.states[j, 0]], [run.states[j, 1]])
        text.set_text(f"step {i}")
        return [ref_dot, *trails, *heads, text]

    anim = FuncAnimation(fig, frame, frames=range(0, n, stride), blit=False)
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)


def _finish(ax, own: bool, path):
    """Saves and closes a figure this module created (``own``) when a path is given."""
    if own and path is not None:
        plt = _plt()
        ax.figure.tight_layout()
        ax.figure.savefig(path, dpi=110)
        plt.close(ax.figure)
    return ax


def _obstacle_mask(problem: Problem, k: int, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    rx, ry, _ = pb.reference(problem, k)
    return pb.collides(problem, xs[:, None] + rx, ys[None, :] + ry)


def plot_value_slice(table, k: int, theta_index: int, path=None, *, ax=None, what: str = "value"):
    """V (or the policy's v or w) over ``(ex, ey)`` at step ``k`` and heading node ``theta_index``.

    Obstacles and the map border are drawn where they lie in error coordinates at ``k``
    (hatched), i.e. the set of errors that would put the robot outside the free space.
    """
    plt = _plt()
    _, xs, ys, ths = table.axes
    controls = table.controls[table.policy_index[k, :, :, theta_index]]  # [X, Y, 2]
    data = {"value": table.value[k, :, :, theta_index], "v": controls[..., 0], "w": controls[..., 1]}[what]
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
    im = ax.pcolormesh(xs, ys, data.T, shading="auto", cmap="viridis" if what == "value" else "coolwarm")
    motion = table.problem.motion_model  # the controls' own names and units ("delta [rad]" for a bicycle)
    names = dict(zip(("v", "w")[-motion.n_controls:], zip(motion.controls, motion.units, strict=True), strict=True))
    label = "V" if what == "value" else "{} [{}]".format(*names.get(what, (what, "unused")))
    ax.figure.colorbar(im, ax=ax, label=label)
    mask = _obstacle_mask(table.problem, k, xs, ys)
    if mask.any():
        ax.contourf(xs, ys, mask.T.astype(float), levels=[0.5, 1.5], hatches=["//"], colors="none")
        ax.contour(xs, ys, mask.T.astype(float), levels=[0.5], colors="tab:red", linewidths=1.5)
    ax.set_xlabel("ex [m]")
    ax.set_ylabel("ey [m]")
    ax.set_aspect("equal")
    ax.set_title(f"{label.split(' [')[0]} at k={k}, eth={ths[theta_index]:+.2f} rad")
    return _finish(ax, own, path)


def plot_theta_slice(table, k: int, y_index: int, path=None, *, ax=None):
    """V over ``(ex, eth)`` at step ``k`` and ``ey`` node ``y_index``."""
    plt = _plt()
    _, xs, ys, ths = table.axes
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
    im = ax.pcolormesh(xs, ths, table.value[k, :, y_index, :].T, shading="auto")
    ax.figure.colorbar(im, ax=ax, label="V")
    ax.set_xlabel("ex [m]")
    ax.set_ylabel("eth [rad]")
    ax.set_title(f"V at k={k}, ey={ys[y_index]:+.2f} m")
    return _finish(ax, own, path)


def plot_convergence(residual_history, path=None, *, ax=None, tol: float | None = None):
    """Bellman residual per improvement pass (log scale)."""
    plt = _plt()
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(5, 3.5))
    r = np.asarray(residual_history, float)
    ax.semilogy(np.arange(1, len(r) + 1), np.maximum(r, 1e-12), "o-")
    if tol is not None:
        ax.axhline(tol, color="k", ls="--", lw=1, label=f"tol {tol:g}")
        ax.legend()
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # passes are whole numbers
    ax.set_xlabel("improvement pass")
    ax.set_ylabel("sup-norm Bellman residual")
    ax.grid(True, which="both", alpha=0.3)
    return _finish(ax, own, path)
