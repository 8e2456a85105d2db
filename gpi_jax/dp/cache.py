"""JAX's persistent compilation cache in a private per-user directory.

A second process that solves a grid of the same shapes loads the compiled solver from disk
instead of compiling it again. JAX runs what it finds in the cache directory as trusted code, so
the directory must be private: :func:`enable_compile_cache` creates it with mode 0700 and refuses
one that another user owns or that others may write to.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

__all__ = ["default_cache_dir", "enable_compile_cache"]


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/gpi_jax/xla`` (``~/.cache/gpi_jax/xla`` when the variable is unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "gpi_jax" / "xla"


def _check_private(path: Path) -> None:
    info = path.stat()
    if not stat.S_ISDIR(info.st_mode):
        raise ValueError(f"compile cache {path} is not a directory")
    if hasattr(os, "getuid") and info.st_uid != os.getuid():
        raise ValueError(f"compile cache {path} belongs to another user; JAX would run its contents as "
                         "trusted code: use a directory of your own")
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise ValueError(f"compile cache {path} is writable by others (mode {stat.S_IMODE(info.st_mode):o}); "
                         "JAX would run its contents as trusted code: chmod 700 it or use another directory")


def _check_ancestors(path: Path) -> None:
    """Refuses a cache whose parent folders others may write without the sticky bit (they could swap it)."""
    for parent in path.resolve().parents:
        info = parent.stat()
        if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not info.st_mode & stat.S_ISVTX:
            raise ValueError(f"compile cache {path} lies under {parent}, which others may write (mode "
                             f"{stat.S_IMODE(info.st_mode):o}, no sticky bit) and so replace the cache: use "
                             "a directory of your own")


def enable_compile_cache(path: str | os.PathLike | None = None) -> Path:
    """Points JAX's persistent compilation cache at a private directory, created if missing.

    Every compiled program is cached (no minimum compile time or size), so the solver's small
    seam-check program is reused too. Call it before the first compilation of the process.

    Args:
        path: the directory (default :func:`default_cache_dir`).

    Returns:
        The directory in use.

    Raises:
        ValueError: the directory is not private (another owner, or writable by group or others).
    """
    import jax

    if path is not None and not str(path).strip():
        raise ValueError("compile cache path is empty; give a directory (or none for the default)")
    cache = Path(path).expanduser() if path is not None else default_cache_dir()
    cache.mkdir(mode=0o700, parents=True, exist_ok=True)
    _check_private(cache)
    _check_ancestors(cache)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache
