"""Restricted unpickling for data files: built-in containers and NumPy arrays only.

GRAB sequences and MANO models hold pickles, and an ordinary unpickler runs
whatever callable a pickle names. :class:`RestrictedUnpickler` resolves only
the globals that pickles of dicts, strings, numbers and NumPy arrays use, and
raises :class:`RefusedGlobalError` for any other; loaders that need more (the
MANO loader's chumpy stand-ins and scipy.sparse) subclass it.
"""

from __future__ import annotations

import importlib
import pickle
from typing import Any

import numpy as np

__all__ = ["RefusedGlobalError", "RestrictedUnpickler"]

# Built-ins a pickle of containers and arrays may reference (plain types,
# nothing callable with side effects).
_SAFE_BUILTINS = frozenset(
    {"object", "set", "frozenset", "list", "dict", "tuple", "int", "float", "complex", "bool"}
    | {"str", "bytes", "bytearray", "slice"}
)
# Pickle's own helpers: protocol 0-1 objects and protocol-2 bytes from Python 3.
_PICKLE_HELPERS = frozenset({("copyreg", "_reconstructor"), ("_codecs", "encode")})
# Python 2 names of the modules above (MANO's pickle was written by Python 2).
_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}

# NumPy globals used by array, dtype and scalar pickles, and the modules
# that may name them (NumPy 1.x writes ``numpy.core.*``, NumPy 2.x
# ``numpy._core.*``).
_NUMPY_GLOBALS = frozenset({"_reconstruct", "scalar", "_frombuffer", "ndarray", "dtype", "matrix"})
_NUMPY_MODULES = frozenset(
    {"numpy"}
    | {f"numpy.{core}.{sub}" for core in ("core", "_core") for sub in ("multiarray", "numeric")}
)


class RefusedGlobalError(pickle.UnpicklingError):
    """A pickle names a global outside the allow-list; ``module`` and ``name`` say which."""

    def __init__(self, module: str, name: str, allowed: str) -> None:
        super().__init__(f"refusing to load global {module}.{name} (not {allowed})")
        self.module = module
        self.name = name

    @property
    def qualified_name(self) -> str:
        return f"{self.module}.{self.name}"


def _numpy_global(module: str, name: str) -> Any:
    """A NumPy pickling helper, preferring NumPy 2's ``numpy._core`` home."""
    if name in ("ndarray", "dtype", "matrix"):
        return getattr(np, name)
    for candidate in (module.replace("numpy.core", "numpy._core", 1), module):
        try:
            return getattr(importlib.import_module(candidate), name)
        except (ImportError, AttributeError):
            continue
    raise pickle.UnpicklingError(f"unknown NumPy global {module}.{name}")


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves built-in containers and NumPy array types, nothing else.

    Subclasses allow more by overriding :meth:`find_class` (calling this one
    for the names they do not handle) and :attr:`allowed`, which the refusal
    message quotes.
    """

    allowed = "a built-in container or NumPy array type"

    def find_class(self, module: str, name: str) -> Any:
        py3_module = _PY2_MODULES.get(module, module)
        if py3_module in _NUMPY_MODULES and name in _NUMPY_GLOBALS:
            return _numpy_global(py3_module, name)
        if py3_module == "builtins" and name in _SAFE_BUILTINS:
            return super().find_class(py3_module, name)
        if (py3_module, name) in _PICKLE_HELPERS:
            return super().find_class(py3_module, name)
        raise RefusedGlobalError(module, name, self.allowed)
