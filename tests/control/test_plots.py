"""Figures a user looks at: whole-number pass ticks, legends off the data, labelled axes."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")


from gpi_jax import Problem, p_controller, run_course  # noqa: E402
from gpi_jax.control import plots  # noqa: E402


def test_the_convergence_plot_ticks_whole_passes_only(tmp_path):
    ax = plots.plot_convergence([179.0, 4.35e-4], tol=1e-3)
    ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
    assert ticks and all(float(t).is_integer() for t in ticks)


def test_the_paths_legend_sits_below_the_map_and_every_path_has_its_own_style(tmp_path, monkeypatch):
    problem = Problem()
    run = run_course(problem, p_controller(problem), steps=20)
    seen = {}
    real_savefig = matplotlib.figure.Figure.savefig

    def keep(fig, *args, **kwargs):
        seen["fig"] = fig
        return real_savefig(fig, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    plots.plot_paths(problem, {"a": run, "b": run, "c": run}, tmp_path / "paths.png")
    ax = seen["fig"].axes[0]
    fig = seen["fig"]
    fig.canvas.draw()
    legend = ax.get_legend().get_window_extent()
    assert legend.y1 <= ax.get_window_extent().y0  # below the axes: covers no obstacle and no path
    styles = {(line.get_linestyle(), line.get_linewidth()) for line in ax.lines if line.get_label()[:1] in "abc"}
    assert len(styles) == 3
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]"
    assert (tmp_path / "paths.png").stat().st_size > 0


def test_the_animation_has_labelled_axes(tmp_path, monkeypatch):
    problem = Problem()
    run = run_course(problem, p_controller(problem), steps=6)
    labels = {}
    real = matplotlib.axes.Axes.set_ylabel

    def keep(ax, text, *args, **kwargs):
        labels["y"] = text
        return real(ax, text, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "set_ylabel", keep)
    plots.animate_runs(problem, {"p": run}, tmp_path / "run.gif", stride=3)
    assert labels["y"] == "y [m]" and (tmp_path / "run.gif").stat().st_size > 0
