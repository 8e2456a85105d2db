"""A wall-clock limit for calls into CasADi.

CasADi releases Python's global lock while it solves, so a solve can run in a worker thread while
the caller waits for it at most a deadline. A solve that runs past it cannot be stopped: it goes on
in the background, and :meth:`Deadline.run` refuses new work (returns at once) until it finishes,
unless :meth:`Deadline.leave_stray` leaves it to its worker and starts a new one. The workers are
daemon threads, not ``concurrent.futures``' (whose workers are joined at exit): a solve that never
returns must not hold the process open.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

__all__ = ["MAX_STRAYS", "Deadline"]

#: Jobs past their deadline that :meth:`Deadline.leave_stray` leaves running at once. Each may hold a
#: core for as long as it runs: a fatrop solve in its restoration phase did not return within a minute.
MAX_STRAYS = 2


class _Worker:
    """One persistent thread that runs the jobs handed to it, one at a time."""

    def __init__(self) -> None:
        self.job: Callable[[], Any] | None = None
        self.result: Any = None
        self.start = threading.Event()
        self.done = threading.Event()
        self.done.set()
        threading.Thread(target=self._work, name="cec-deadline", daemon=True).start()

    def _work(self) -> None:
        while True:
            self.start.wait()
            self.start.clear()
            job, self.job = self.job, None
            try:
                self.result = (True, job())
            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                self.result = (False, exc)
            self.done.set()


class Deadline:
    """Runs a job on a worker thread and waits for it at most ``timeout`` seconds."""

    def __init__(self) -> None:
        self._setup()

    def __getstate__(self) -> dict:
        return {}  # a copy (e.g. in another process) gets a worker of its own

    def __setstate__(self, state: dict) -> None:
        self._setup()

    def _setup(self) -> None:
        self._worker = _Worker()
        self._strays: list[_Worker] = []

    @property
    def busy(self) -> bool:
        """Whether a job that ran past its deadline is still running (on the current worker)."""
        return not self._worker.done.is_set()

    @property
    def strays(self) -> int:
        """Jobs left to their workers by :meth:`leave_stray` that are still running."""
        return sum(not w.done.is_set() for w in self._strays)

    def leave_stray(self) -> bool:
        """Leaves a job that ran past its deadline to its worker and starts a new worker for the next.

        Returns:
            Whether it did: ``False`` while :data:`MAX_STRAYS` left earlier still run, or when the
            current worker is idle. The caller must not share the stray's state (its solver) with
            the jobs that follow.
        """
        if not self.busy or self.strays >= MAX_STRAYS:
            return False
        idle = next((w for w in self._strays if w.done.is_set()), None)  # a stray that has ended, reused
        if idle is not None:
            self._strays.remove(idle)
        self._strays.append(self._worker)
        self._worker = idle or _Worker()  # so at most 1 + MAX_STRAYS threads, ever
        return True

    def run(self, job: Callable[[], Any], timeout: float) -> tuple[bool, Any]:
        """``(True, job())`` if the job finished within ``timeout`` seconds, else ``(False, None)``.

        Returns ``(False, None)`` at once while an earlier job is still running. Exceptions of the
        job are raised here.
        """
        if self.busy or timeout <= 0:
            return False, None
        timeout = min(timeout, threading.TIMEOUT_MAX)  # a longer wait is refused by the OS's timer
        w = self._worker
        w.done.clear()
        w.job = job
        w.start.set()
        if not w.done.wait(timeout):
            return False, None
        ok, value = w.result
        if not ok:
            raise value
        return True, value
