"""CasADi functions compiled to C once, kept in an on-disk cache shared by processes and runs.

CasADi's own JIT (``{"jit": True}``) writes ``jit_tmp*.c`` and ``tmp_casadi_compiler_shell*``
into the current working directory, compiles again in every process, and leaves the files
behind when a process exits without destroying its functions.  ``compiled_functions``
generates the C code of the given functions, compiles it into a shared library in
``cache_dir()`` named by a hash of the functions, the flags and the compiler, and loads it
from there whenever the same functions are built again (any process, any run).

An entry is a directory ``<name>_<key>/`` holding ``<name>_<key>.so`` and ``sha256`` (the
library's digest, ``sha256sum -c`` format).  It is built in a private temporary directory in
the cache and published with one atomic rename, under a per-key lock so that parallel
processes compile once; a library whose digest does not match (a truncated or damaged file)
is discarded and rebuilt, never loaded.  Nothing is written to the working directory.

Lives in ``dp_model`` because both ``dp_nmpc`` and ``dp_sysid`` compile with it, and
``dp_sysid`` must not import ``dp_nmpc`` (``dp_nmpc`` imports ``dp_sysid``).
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import time
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import casadi as ca

#: Part of every key: raise it when the entry layout or the code generation changes.
FORMAT_VERSION = "1"
#: Temporary build and trash directories older than this (s) belong to dead processes.
STALE_S = 3600.0
#: Name of an entry's digest file.
DIGEST_FILE = "sha256"


class CompileError(RuntimeError):
    """No C compiler, or compiling or loading the generated code failed (the message says why)."""


def cache_dir() -> Path:
    """The cache directory, created: ``$DP_CACHE_DIR``, else ``$DP_NMPC_CACHE`` (its former
    name), else ``$XDG_CACHE_HOME/dp_nmpc``, else ``~/.cache/dp_nmpc``.  If it cannot be
    created or written, a private temporary directory removed at exit (with a warning)."""
    env = os.environ.get("DP_CACHE_DIR") or os.environ.get("DP_NMPC_CACHE")
    if env:
        d = Path(env).expanduser()
    else:
        d = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache").expanduser() / "dp_nmpc"
    try:
        d.mkdir(parents=True, exist_ok=True)
        if os.access(d, os.W_OK | os.X_OK):
            return d
        reason = "not writable"
    except OSError as e:
        reason = str(e)
    return _fallback_dir(str(d), reason)


_FALLBACK: dict[str, Path] = {}


def _fallback_dir(wanted: str, reason: str) -> Path:
    if wanted not in _FALLBACK:
        tmp = Path(tempfile.mkdtemp(prefix="dp_cache_"))
        atexit.register(shutil.rmtree, tmp, True)
        warnings.warn(f"compile cache {wanted}: {reason}; compiling into {tmp} for this process "
                      "only (set DP_CACHE_DIR to a writable directory)", stacklevel=3)
        _FALLBACK[wanted] = tmp
    return _FALLBACK[wanted]


def find_compiler() -> str | None:
    """Path of ``$CC`` (default ``gcc``), else of ``cc``; None without a C compiler."""
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


def cache_key(functions: Sequence[ca.Function], flags: Sequence[str], compiler: str,
              codegen_options: dict[str, Any]) -> str:
    """16 hex digits of the sha256 over everything the library depends on: the serialised
    functions, the compiler flags and path, the code-generation options, CasADi's version and
    the machine architecture."""
    h = hashlib.sha256()
    for f in functions:
        h.update(f.serialize().encode())
    h.update(" ".join(flags).encode())
    h.update(compiler.encode())
    h.update(repr(sorted(codegen_options.items())).encode())
    h.update(ca.__version__.encode())
    h.update(platform.machine().encode())
    h.update(FORMAT_VERSION.encode())
    return h.hexdigest()[:16]


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _verified(entry: Path) -> Path | None:
    """The entry's library if it is there and matches its recorded digest, else None."""
    so = entry / f"{entry.name}.so"
    try:
        recorded = (entry / DIGEST_FILE).read_text().split()[0]
        return so if _sha256(so) == recorded else None
    except (OSError, IndexError):
        return None


def _discard(path: Path) -> None:
    """Remove an entry (or stale temporary directory): renamed away first, so a reader sees
    either the whole entry or none."""
    if not path.exists():
        return
    trash = path.with_name(f".trash-{path.name}-{os.getpid()}-{time.monotonic_ns()}")
    with contextlib.suppress(FileNotFoundError):
        os.rename(path, trash)
    shutil.rmtree(trash, ignore_errors=True)


def _sweep(root: Path) -> None:
    """Remove build and trash directories that processes killed mid-build left behind."""
    now = time.time()
    for p in [*root.glob(".build-*"), *root.glob(".trash-*")]:
        with contextlib.suppress(OSError):
            if now - p.stat().st_mtime > STALE_S:
                shutil.rmtree(p, ignore_errors=True)


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Exclusive advisory lock (released by the kernel if the holder dies)."""
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _run_compiler(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """One compiler invocation (a seam for tests that count compilations)."""
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, check=False)


def _build(functions: Sequence[ca.Function], flags: Sequence[str], compiler: str,
           codegen_options: dict[str, Any], entry: Path) -> None:
    """Generate, compile, and publish ``entry`` atomically."""
    root = entry.parent
    _sweep(root)
    tmp = Path(tempfile.mkdtemp(prefix=f".build-{entry.name}-", dir=root))
    try:
        gen = ca.CodeGenerator(f"{entry.name}.c", dict(codegen_options))
        for f in functions:
            gen.add(f)
        src = Path(gen.generate(str(tmp) + os.sep))
        so = tmp / f"{entry.name}.so"
        cmd = [compiler, *flags, src.name, "-o", so.name, "-lm"]
        r = _run_compiler(cmd, tmp)
        if r.returncode != 0 or not so.is_file():
            raise CompileError(f"compiling {entry.name} failed ({' '.join(cmd)}): "
                               f"{(r.stderr or r.stdout).strip()[-2000:]}")
        src.unlink()
        (tmp / DIGEST_FILE).write_text(f"{_sha256(so)}  {so.name}\n")
        try:
            os.rename(tmp, entry)
        except OSError:                                          # published meanwhile (no lock?)
            if _verified(entry) is None:
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def compiled_functions(functions: Sequence[ca.Function], flags: Sequence[str], name: str,
                       codegen_options: dict[str, Any] | None = None) -> list[ca.Function]:
    """The same functions, compiled into one shared library in the cache (built on first use).

    ``flags``: the whole compiler command line but the files, e.g. ``["-O2", "-fPIC",
    "-shared"]``; ``name``: the entry's prefix (letters, digits, ``_``); ``codegen_options``:
    ``casadi.CodeGenerator`` options.  Raises ``CompileError`` without a working compiler.
    """
    compiler = find_compiler()
    if compiler is None:
        raise CompileError("no C compiler found ($CC, gcc, cc)")
    opts = dict(codegen_options or {})
    root = cache_dir()
    entry = root / f"{name}_{cache_key(functions, flags, compiler, opts)}"
    so = _verified(entry)
    if so is None:
        try:
            with _locked(root / f".{entry.name}.lock"):
                so = _verified(entry)                            # built while we waited?
                if so is None:
                    _discard(entry)                              # damaged or partial: rebuild
                    _build(functions, flags, compiler, opts, entry)
                    so = _verified(entry)
        except OSError as e:
            raise CompileError(f"building {entry}: {e}") from e
        if so is None:
            raise CompileError(f"{entry}: the library just built does not match its digest")
    try:
        return [ca.external(f.name(), str(so)) for f in functions]
    except RuntimeError as e:
        raise CompileError(f"{so} cannot be loaded ({e}); delete it to rebuild") from e


__all__ = ["CompileError", "cache_dir", "cache_key", "compiled_functions", "find_compiler"]
