"""Temporary files beside a target, named by their writer, for writes that rename into place.

A temporary is named with its writer's host, boot and PID, so that a later write can tell a dead
writer's leftover from a live writer's file, even on a folder shared between hosts or containers.
Tables (:mod:`gpi_jax.io.files`) and solver checkpoints (:mod:`gpi_jax.dp.checkpoint`) both use it,
and :func:`unwritable` to refuse a target before the work that would write it.
"""

from __future__ import annotations

import os
import socket
import stat
import tempfile
import time
from pathlib import Path

__all__ = ["owner_tag", "path_kind", "remove_stale_temporaries", "temporary_file", "temporary_name", "unwritable"]


def path_kind(path) -> str:
    """``"missing"``, ``"file"``, ``"dir"`` or ``"other"`` (a FIFO, a device) at ``path``, links followed.

    Asked with ``os.stat``: its other errors are raised, where ``Path.exists`` may swallow them.

    Raises:
        OSError: the system refuses the name (too long, a loop of links, no permission).
    """
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return "missing"
    return "file" if stat.S_ISREG(mode) else "dir" if stat.S_ISDIR(mode) else "other"


def unwritable(path: Path) -> str | None:
    """Why no file could ever be written at ``path`` (a folder there, a file above it, a name the system
    refuses), or ``None``; a folder that does not exist yet is no reason (the writers create it)."""
    try:
        if path_kind(path) == "dir":
            return "is a directory; give a file name"
        above = next(((q, k) for q, k in ((q, path_kind(q)) for q in path.parents) if k != "missing"), None)
    except OSError as exc:
        return f"cannot be written: {exc.strerror or exc}"
    return None if above is None or above[1] == "dir" else f"lies under {above[0]}, which is not a directory"


def _boot_id() -> str:
    """This host's boot identity (Linux), so that a temporary's owner is known across PID namespaces."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as fh:
            return fh.read().strip()[:8]
    except OSError:
        return "noboot"


def owner_tag() -> str:
    """``host-boot-pid`` of this writer (dots in the host name become ``_``: a dot ends the tag in a name)."""
    return f"{socket.gethostname()[:32].replace('.', '_')}-{_boot_id()}-{os.getpid()}"


def _prefix(path: Path) -> str:
    return f".{path.name}.{owner_tag()}."


def temporary_name(path: Path) -> str:
    """The name a write of ``path`` uses until it is renamed into place (the folder's name limit applies)."""
    return f"{_prefix(path)}XXXXXXXX.tmp"


def temporary_file(path: Path) -> tuple[int, str]:
    """``(fd, name)`` of a new temporary beside ``path`` (:func:`tempfile.mkstemp`), after removing stale ones."""
    remove_stale_temporaries(path)  # a writer killed mid-write (SIGKILL) leaves its temporary
    return tempfile.mkstemp(prefix=_prefix(path), suffix=".tmp", dir=path.parent)


_STALE_AFTER_S = 7 * 24 * 3600  # a temporary of another host or boot is removed only once this old


def remove_stale_temporaries(path: Path) -> None:
    """Deletes temporaries of earlier writes of ``path`` whose writer is surely gone.

    A temporary is named with its writer's host, boot and PID. One of this host and boot whose PID
    no longer runs is removed; one of another host or boot (a shared folder) only once it is a week
    old, since its writer's PID means nothing here.
    """
    host_boot = owner_tag().rsplit("-", 1)[0]
    for tmp in path.parent.glob(f".{path.name}.*.tmp"):
        owner = tmp.name[len(path.name) + 2:].split(".", 1)[0]
        tag, _, pid = owner.rpartition("-")
        try:
            if tag == host_boot and pid.isdigit():
                try:
                    os.kill(int(pid), 0)  # still running: its write may be in progress
                    continue
                except ProcessLookupError:
                    pass
                except PermissionError:
                    continue
            elif time.time() - tmp.stat().st_mtime < _STALE_AFTER_S:
                continue
            tmp.unlink(missing_ok=True)
        except OSError:
            continue
