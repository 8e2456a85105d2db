"""Calling a ``casadi.Function`` on numpy arrays bound once, without conversions per call."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

__all__ = ["BufferedCall"]


class BufferedCall:
    """Calls a ``casadi.Function`` through its ``FunctionBuffer``, on numpy arrays bound once.

    A plain call converts every input and output between numpy and ``DM`` at every call, which
    costs as much as a good part of a small warm-started NLP solve; the buffer reads and writes the
    bound arrays in place.

    Attributes:
        function: the wrapped function.
        inputs: input name -> float array of its nonzeros (column-major), kept between calls. The
            buffer holds these very arrays: write into them (``a[:] = ...``), never rebind them.
        outputs: output name -> float array, overwritten by each call (copy what must persist).
    """

    def __init__(self, f: ca.Function) -> None:
        self.function = f
        self.buffer, self._eval = f.buffer()
        self.inputs = {f.name_in(i): np.zeros(f.nnz_in(i)) for i in range(f.n_in())}
        self.outputs = {f.name_out(i): np.zeros(f.nnz_out(i)) for i in range(f.n_out())}
        for i, a in enumerate(self.inputs.values()):
            self.buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outputs.values()):
            self.buffer.set_res(i, memoryview(a))

    def __call__(self, **args: np.ndarray | None) -> dict[str, np.ndarray]:
        """Writes the named inputs (``None``: zeros; unnamed ones keep their values), evaluates."""
        for name, arg in args.items():
            if arg is None:
                self.inputs[name].fill(0.0)
            else:
                self.inputs[name][:] = arg
        self._eval()
        return self.outputs

    def stats(self) -> dict[str, Any]:
        """``Function.stats`` of the buffer's memory (the last call)."""
        return self.buffer.stats()

    # The buffer cannot be pickled: pickle the function and the inputs, and bind a new buffer on
    # load (deepcopy goes the same way; the copy's buffer has its own working memory).
    def __getstate__(self) -> dict[str, Any]:
        return {"function": self.function, "inputs": {k: v.copy() for k, v in self.inputs.items()}}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["function"])
        for name, val in state["inputs"].items():
            self.inputs[name][:] = val
