"""The README's Python blocks run as written."""

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def run_block(heading: str, tmp_path, monkeypatch, capsys) -> str:
    """Runs the first Python block after ``heading`` in ``tmp_path``; returns what it printed."""
    text = README.read_text()
    code = re.search(r"```python\n(.*?)```", text[text.index(heading):], re.S).group(1)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, f"README {heading}", "exec"), {"__name__": "__readme__"})
    return capsys.readouterr().out


def test_quick_start_runs_and_writes_its_table_and_plot(tmp_path, monkeypatch, capsys):
    out = run_block("## Python quick start", tmp_path, monkeypatch, capsys)
    assert "converged: True" in out and "collision steps: 0" in out
    assert (tmp_path / "tables" / "quickstart.h5").stat().st_size > 0
    assert (tmp_path / "quickstart.png").stat().st_size > 0


def test_own_track_block_runs(tmp_path, monkeypatch, capsys):
    out = run_block("### Your own track", tmp_path, monkeypatch, capsys)
    assert out.count("collision steps: 0") == 2
    assert (tmp_path / "tables" / "circle.h5").stat().st_size > 0
