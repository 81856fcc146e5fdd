"""Compile CasADi functions to C with the system compiler, cached on disk by content hash."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca


def cache_dir() -> Path:
    """``$DP_NMPC_CACHE`` or ``~/.cache/dp_nmpc``."""
    d = Path(os.environ.get("DP_NMPC_CACHE", Path.home() / ".cache" / "dp_nmpc"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def compiled(functions: list[ca.Function], flags: list[str], name: str = "rti") -> list[ca.Function]:
    """The same functions, compiled into one shared library (or unchanged without a compiler).

    The cache key hashes the serialised functions, the flags and the CasADi version, so a
    change of model, horizon or options recompiles and nothing stale is ever loaded.
    """
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        warnings.warn("no C compiler found: running the NMPC preparation in CasADi's SX virtual "
                      "machine (slower); install gcc for the compiled path", stacklevel=2)
        return functions
    h = hashlib.sha256()
    for f in functions:
        h.update(f.serialize().encode())
    h.update(" ".join(flags).encode())
    h.update(ca.__version__.encode())
    key = h.hexdigest()[:16]
    so = cache_dir() / f"{name}_{key}.so"
    if not so.exists():
        with tempfile.TemporaryDirectory() as tmp:
            gen = ca.CodeGenerator(f"{name}_{key}.c", {"with_header": False})
            for f in functions:
                gen.add(f)
            src = Path(gen.generate(tmp + os.sep))
            tmp_so = Path(tmp) / so.name
            cmd = [cc, *flags, str(src), "-o", str(tmp_so), "-lm"]
            try:
                subprocess.run(cmd, check=True, capture_output=True, text=True)
            except subprocess.CalledProcessError as e:
                warnings.warn(f"compiling the NMPC functions failed ({' '.join(cmd)}): {e.stderr}; "
                              "using the SX virtual machine", stacklevel=2)
                return functions
            # Atomic publish: parallel processes may compile the same key at once.
            part = so.with_suffix(f".{os.getpid()}.part")
            shutil.copy(tmp_so, part)
            os.replace(part, so)
    return [ca.external(f.name(), str(so)) for f in functions]
