"""Lazy package exports: public names that load their modules on first use (PEP 562).

A package that re-exported its names eagerly would load everything its modules import (JAX,
CasADi) as soon as one part is imported; ``python -m gpi_jax.solve --help`` must not pay that.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: Mapping[str, str], namespace: dict) -> tuple[Callable, Callable]:
    """``(__getattr__, __dir__)`` for ``package`` whose name ``n`` lives in module ``package.exports[n]``.

    Each name is imported on first access and then cached in ``namespace`` (the package's globals).
    """
    def __getattr__(name: str):
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{module}"), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__
