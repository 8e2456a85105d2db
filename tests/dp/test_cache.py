"""The persistent compilation cache: private directories only, used across processes."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

import pytest

from gpi_jax.dp.cache import default_cache_dir, enable_compile_cache

pytestmark = pytest.mark.slow  # see pyproject's markers: left out by -m 'not slow'

TINY = ["--nx", "5", "--nth", "6", "--nv", "3", "--nw", "3", "--extent", "0.5", "--no-progress"]


def test_default_directory_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "gpi_jax" / "xla"


def test_directory_is_created_private(tmp_path):
    import jax

    path = enable_compile_cache(tmp_path / "a" / "b")
    assert path.is_dir() and stat.S_IMODE(path.stat().st_mode) == 0o700
    assert jax.config.jax_compilation_cache_dir == str(path)


def test_a_directory_others_may_write_is_refused(tmp_path):
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    with pytest.raises(ValueError, match="writable by others"):
        enable_compile_cache(shared)


def _cli(tmp_path, *extra):
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "xdg"))
    return subprocess.run([sys.executable, "-m", "gpi_jax.solve", *TINY, *extra], capture_output=True, text=True,
                          timeout=300, env=env)


def test_cli_fills_the_cache_and_a_second_process_reuses_it(tmp_path):
    cache = tmp_path / "xdg" / "gpi_jax" / "xla"
    first = _cli(tmp_path, "--out", str(tmp_path / "a.h5"))
    assert first.returncode == 0, first.stderr
    entries = sorted(p.name for p in cache.iterdir())
    assert entries  # the solver's programs were written
    second = _cli(tmp_path, "--out", str(tmp_path / "b.h5"))
    assert second.returncode == 0, second.stderr
    assert sorted(p.name for p in cache.iterdir()) == entries  # same programs: read, not compiled anew


def test_cli_without_cache_writes_none(tmp_path):
    run = _cli(tmp_path, "--no-compile-cache", "--out", str(tmp_path / "a.h5"))
    assert run.returncode == 0, run.stderr
    assert not (tmp_path / "xdg" / "gpi_jax").exists()


def test_cli_refuses_a_shared_cache_in_one_line(tmp_path):
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    run = _cli(tmp_path, "--compile-cache", str(shared), "--out", str(tmp_path / "a.h5"))
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1 and "writable by others" in run.stderr
    assert not (tmp_path / "a.h5").exists()
