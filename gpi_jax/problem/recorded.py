"""Stand-ins for a user's functions that a loaded table knows only by their records."""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["RecordedCost", "RecordedFunction", "function_record"]


@dataclasses.dataclass(frozen=True)
class RecordedCost:
    """A user state cost known only by its record in a table (name and fingerprint on the grid).

    A loaded table cannot rebuild the user's function: its ``problem.cost`` is this stand-in,
    which refuses to be evaluated. Pass the :class:`Problem` that holds the function to the
    table's consumers instead (they check it against this record).
    """

    name: str  # "user:<function name>"
    digest: str  # SHA-256 of the state cost on the table's grid

    def __call__(self, *_args: Any) -> Any:
        raise ValueError(f"this table was solved with the user cost {self.name!r}; pass the Problem that holds "
                         "that function (e.g. load_policy(path, problem=...))")


@dataclasses.dataclass(frozen=True)
class RecordedFunction:
    """A user motion or noise function known only by its record in a table (``"user:<name>#<fingerprint>"``).

    Like :class:`RecordedCost`, it refuses to be evaluated: pass the :class:`Problem` that holds the
    function to the table's consumers (they check it against this record).
    """

    record: str  # "user:<function name>#<16 hex digits>"
    what: str  # "motion" or "sigma"

    def __call__(self, *_args: Any) -> Any:
        raise ValueError(f"this table was solved with the user {self.what} {self.record!r}; pass the Problem that "
                         "holds that function (e.g. load_policy(path, problem=...))")


def function_record(fn: Any, fingerprint: str) -> str:
    """``"user:<function name>#<fingerprint>"``."""
    return f"user:{getattr(fn, '__name__', type(fn).__name__)}#{fingerprint}"
