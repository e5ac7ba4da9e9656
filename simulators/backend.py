"""A switch between a compiled (numba) path and its numpy reference, chosen once per process."""

from __future__ import annotations

import importlib.util
import os
from typing import Literal

BackendName = Literal["numba", "numpy"]


class BackendSwitch:
    """``numba`` when it is installed and the environment variable does not say ``numpy``; settable.

    The numpy code stays the reference the compiled kernels are tested against; the variable (or
    :meth:`set`) selects it for a comparison or a machine without numba.
    """

    def __init__(self, env_var: str, what: str) -> None:
        self.env_var = env_var
        self.what = what
        self._name: str | None = None

    def get(self) -> str:
        if self._name is None:
            wanted = os.environ.get(self.env_var, "numba") != "numpy"
            self._name = "numba" if wanted and importlib.util.find_spec("numba") is not None else "numpy"
        return self._name

    def set(self, name: BackendName) -> str:
        """Select the backend; returns the previous one. ``numba`` fails here, not mid-render, without it."""
        previous = self.get()
        if name == "numba":
            import simulators.optics.kernels  # noqa: F401
        elif name != "numpy":
            raise ValueError(f"{self.what} backend must be 'numba' or 'numpy', got {name!r}")
        self._name = name
        return previous
