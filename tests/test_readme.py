"""The README's code blocks run as written, and it stays short."""

import pathlib
import re
import shlex
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def block(heading: str, lang: str) -> str:
    """The first ``lang`` block after ``heading``."""
    text = README.read_text()
    return re.search(rf"```{lang}\n(.*?)```", text[text.index(heading):], re.S).group(1)


def run_python(heading: str, tmp_path, monkeypatch, capsys) -> str:
    """Runs the first Python block after ``heading`` in ``tmp_path``; returns what it printed."""
    monkeypatch.chdir(tmp_path)
    exec(compile(block(heading, "python"), f"README {heading}", "exec"), {"__name__": "__readme__"})
    return capsys.readouterr().out


def test_the_readme_is_at_most_150_lines_and_links_the_docs():
    text = README.read_text()
    assert len(text.splitlines()) <= 150
    for name in re.findall(r"\]\((docs/[^)]+|LICENSE)\)", text):
        assert (ROOT / name).is_file(), name


def test_quick_start_runs_and_writes_its_table_and_plot(tmp_path, monkeypatch, capsys):
    out = run_python("## Python quick start", tmp_path, monkeypatch, capsys)
    assert "converged: True" in out and "collision steps: 0" in out
    assert (tmp_path / "tables" / "quickstart.h5").stat().st_size > 0
    assert (tmp_path / "quickstart.png").stat().st_size > 0


def test_own_track_block_runs(tmp_path, monkeypatch, capsys):
    out = run_python("### Your own track", tmp_path, monkeypatch, capsys)
    assert out.count("collision steps: 0") == 2
    assert (tmp_path / "tables" / "circle.h5").stat().st_size > 0


@pytest.mark.slow
def test_command_line_block_runs(tmp_path):
    for line in block("### From the command line", "bash").strip().splitlines():
        argv = shlex.split(line)
        assert argv[:2] == ["python", "-m"], line
        run = subprocess.run([sys.executable, *argv[1:]], cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert run.returncode == 0, (line, run.stderr[-2000:])
    assert (tmp_path / "results" / "compare.csv").stat().st_size > 0


def test_the_two_commands_are_the_ones_that_install_and_test():
    install, test = (block(h, "bash").strip() for h in ("Install and solve", "Install the test extras"))
    assert install.startswith("pip install -e . && python -m gpi_jax.solve")
    assert test in (ROOT / ".ci" / "run").read_text()  # CI calls the README's test command
    assert 'pip install -e ".[dev]"' in test
    assert re.search(r"^dev = \[", (ROOT / "pyproject.toml").read_text(), re.M)


def test_the_own_vehicle_block_makes_a_bicycle_among_shelves(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    scope: dict = {"__name__": "__readme__"}
    exec(compile(block("### Your own vehicle and map", "python"), "README own vehicle", "exec"), scope)
    bike, noisy = scope["bike"], scope["noisy"]
    assert bike.motion == "bicycle" and [ob.kind for ob in bike.obstacles] == ["rectangle", "rotated_rectangle"]
    assert noisy.sigma_bound == pytest.approx((0.06, 0.06, 0.004))
