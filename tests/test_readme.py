"""The README's Python quick start runs as written."""

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_quick_start_runs_and_writes_its_table_and_plot(tmp_path, monkeypatch, capsys):
    text = README.read_text()
    section = text[text.index("## Python quick start"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README quick start", "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out
    assert "converged: True" in out and "collision steps: 0" in out
    assert (tmp_path / "tables" / "quickstart.h5").stat().st_size > 0
    assert (tmp_path / "quickstart.png").stat().st_size > 0


def test_own_track_block_runs(tmp_path, monkeypatch, capsys):
    text = README.read_text()
    section = text[text.index("### Your own track"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README own track", "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out
    assert out.count("collision steps: 0") == 2
    assert (tmp_path / "tables" / "circle.h5").stat().st_size > 0
