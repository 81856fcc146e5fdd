"""Compile the NMPC's CasADi functions to C with the system compiler, cached on disk by hash.

The cache is ``dp_model.compile_cache`` (shared with ``dp_sysid``'s fit functions).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import casadi as ca

from dp_model import compile_cache


def cache_dir() -> Path:
    """The compile cache (``dp_model.compile_cache.cache_dir``: ``$DP_CACHE_DIR`` or
    ``~/.cache/dp_nmpc``)."""
    return compile_cache.cache_dir()


def compiled(functions: list[ca.Function], flags: list[str], name: str = "rti") -> list[ca.Function]:
    """The same functions, compiled into one shared library (or unchanged without a compiler).

    The cache key hashes the serialised functions, the flags and the CasADi version, so a
    change of model, horizon or options recompiles and nothing stale is ever loaded.
    """
    try:
        return compile_cache.compiled_functions(functions, flags, name, {"with_header": False})
    except compile_cache.CompileError as e:
        warnings.warn(f"{e}: running the NMPC preparation in CasADi's SX virtual machine "
                      "(slower); install gcc for the compiled path", stacklevel=2)
        return functions
