"""A wall-clock limit for calls into CasADi.

CasADi releases Python's global lock while it solves, so a solve can run in a worker thread while
the caller waits for it at most a deadline. A solve that runs past it cannot be stopped: it goes on
in the background, and :meth:`Deadline.run` refuses new work (returns at once) until it finishes.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

__all__ = ["Deadline"]


class Deadline:
    """One persistent worker thread that runs a job and is waited for at most ``timeout`` seconds."""

    def __init__(self) -> None:
        self._setup()

    def __getstate__(self) -> dict:
        return {}  # a copy (e.g. in another process) gets a worker of its own

    def __setstate__(self, state: dict) -> None:
        self._setup()

    def _setup(self) -> None:
        self._job: Callable[[], Any] | None = None
        self._result: Any = None
        self._start = threading.Event()
        self._done = threading.Event()
        self._done.set()
        self._thread = threading.Thread(target=self._work, name="cec-deadline", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            self._start.wait()
            self._start.clear()
            job, self._job = self._job, None
            try:
                self._result = (True, job())
            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                self._result = (False, exc)
            self._done.set()

    @property
    def busy(self) -> bool:
        """Whether a job that ran past its deadline is still running."""
        return not self._done.is_set()

    def run(self, job: Callable[[], Any], timeout: float) -> tuple[bool, Any]:
        """``(True, job())`` if the job finished within ``timeout`` seconds, else ``(False, None)``.

        Returns ``(False, None)`` at once while an earlier job is still running. Exceptions of the
        job are raised here.
        """
        if self.busy or timeout <= 0:
            return False, None
        timeout = min(timeout, threading.TIMEOUT_MAX)  # a longer wait is refused by the OS's timer
        self._done.clear()
        self._job = job
        self._start.set()
        if not self._done.wait(timeout):
            return False, None
        ok, value = self._result
        if not ok:
            raise value
        return True, value
