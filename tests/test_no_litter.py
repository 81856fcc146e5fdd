"""Compiled CasADi functions live in the on-disk cache: nothing in the working directory, built
once across processes and runs, damaged entries rebuilt, same code as CasADi's own JIT."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from dp_model import compile_cache

pytestmark = [pytest.mark.closed_loop,          # compiles C code, runs a benchmark
              pytest.mark.skipif(compile_cache.find_compiler() is None, reason="no C compiler")]

LITTER = ("jit_tmp", "tmp_casadi_compiler_shell")


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    """A private, empty compile cache for this test."""
    d = tmp_path / "cache"
    monkeypatch.setenv("DP_CACHE_DIR", str(d))
    return d


@pytest.fixture
def compiles(monkeypatch) -> list[list[str]]:
    """Every compiler command this process runs."""
    calls: list[list[str]] = []
    real = compile_cache._run_compiler

    def counting(cmd, cwd):
        calls.append(list(cmd))
        return real(cmd, cwd)

    monkeypatch.setattr(compile_cache, "_run_compiler", counting)
    return calls


def _function(name: str = "litter_f") -> ca.Function:
    x = ca.SX.sym("x", 3)
    return ca.Function(name, [x], [ca.sin(x) * x[0] + ca.sumsqr(x)])


def _entry(cache: Path, name: str = "litter_f") -> Path:
    (entry,) = [p for p in cache.iterdir() if p.is_dir() and p.name.startswith(name + "_")]
    return entry


def _check(f: ca.Function) -> None:
    x = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(np.asarray(f(x)).ravel(), np.sin(x) * x[0] + x @ x, rtol=1e-15)


def test_second_build_loads_without_compiling(cache, compiles, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (f,) = compile_cache.compiled_functions([_function()], ["-O1", "-fPIC", "-shared"], "litter_f")
    assert len(compiles) == 1 and f.is_a("External")
    _check(f)
    so = next(_entry(cache).glob("*.so"))
    mtime = so.stat().st_mtime_ns
    (g,) = compile_cache.compiled_functions([_function()], ["-O1", "-fPIC", "-shared"], "litter_f")
    assert len(compiles) == 1 and so.stat().st_mtime_ns == mtime
    _check(g)
    (h,) = compile_cache.compiled_functions([_function()], ["-O2", "-fPIC", "-shared"], "litter_f")
    assert len(compiles) == 2                                      # other flags, other entry
    _check(h)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache"]   # nothing in the cwd


def _build_in_child(cache: Path, cwd: Path) -> subprocess.Popen:
    """A fresh interpreter that builds ``_function()`` and prints how often it compiled."""
    code = textwrap.dedent("""
        import casadi as ca
        from dp_model import compile_cache
        n = []
        real = compile_cache._run_compiler
        compile_cache._run_compiler = lambda cmd, cwd: (n.append(1), real(cmd, cwd))[1]
        x = ca.SX.sym("x", 3)
        f = ca.Function("litter_f", [x], [ca.sin(x) * x[0] + ca.sumsqr(x)])
        (g,) = compile_cache.compiled_functions([f], ["-O1", "-fPIC", "-shared"], "litter_f")
        print(len(n), float(g([0.3, -1.2, 2.0])[0]))
    """)
    env = {**os.environ, "DP_CACHE_DIR": str(cache)}
    return subprocess.Popen([sys.executable, "-c", code], cwd=cwd, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_parallel_processes_compile_once_and_later_runs_reuse(cache, tmp_path):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    procs = [_build_in_child(cache, cwd) for _ in range(3)]        # started together
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    counts = [int(o[0].split()[0]) for o in outs]
    assert sum(counts) == 1, counts                                # the others waited and loaded
    later = _build_in_child(cache, cwd)
    out, err = later.communicate(timeout=300)
    assert later.returncode == 0, err[-2000:]
    assert out.split() == ["0", outs[0][0].split()[1]]              # another run: cache hit
    assert list(cwd.iterdir()) == []
    assert not list(cache.glob(".build-*")) and not list(cache.glob(".trash-*"))


@pytest.mark.parametrize("damage", ["truncated", "flipped", "no digest", "no library"])
def test_damaged_entry_is_rebuilt_not_loaded(cache, compiles, damage):
    flags = ["-O1", "-fPIC", "-shared"]
    compile_cache.compiled_functions([_function()], flags, "litter_f")
    entry = _entry(cache)
    so = next(entry.glob("*.so"))
    good = so.read_bytes()
    if damage == "truncated":                                       # a partial write
        so.write_bytes(good[: len(good) // 3])
    elif damage == "flipped":                                       # same size, one byte off
        b = bytearray(good)
        b[len(b) // 2] ^= 0xFF
        so.write_bytes(bytes(b))
    elif damage == "no digest":
        (entry / compile_cache.DIGEST_FILE).unlink()
    else:
        so.unlink()
    assert compile_cache._verified(entry) is None
    (f,) = compile_cache.compiled_functions([_function()], flags, "litter_f")
    assert len(compiles) == 2                                       # rebuilt
    assert compile_cache._verified(_entry(cache)) is not None
    _check(f)


def test_no_compiler_falls_back_to_the_virtual_machine(cache, monkeypatch):
    from dp_nmpc.codegen import compiled

    monkeypatch.setattr(compile_cache, "find_compiler", lambda: None)
    f = _function()
    with pytest.raises(compile_cache.CompileError, match="no C compiler"):
        compile_cache.compiled_functions([f], ["-O1"], "litter_f")
    with pytest.warns(UserWarning, match="virtual machine"):
        (g,) = compiled([f], ["-O1"], name="litter_f")
    assert g is f
    assert not cache.exists() or not any(cache.iterdir())


def test_cache_dir_overrides(tmp_path, monkeypatch):
    for var in ("DP_CACHE_DIR", "DP_NMPC_CACHE", "XDG_CACHE_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert compile_cache.cache_dir() == tmp_path / "home" / ".cache" / "dp_nmpc"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.cache_dir() == tmp_path / "xdg" / "dp_nmpc"
    monkeypatch.setenv("DP_NMPC_CACHE", str(tmp_path / "old"))
    assert compile_cache.cache_dir() == tmp_path / "old"
    monkeypatch.setenv("DP_CACHE_DIR", str(tmp_path / "new"))
    assert compile_cache.cache_dir() == tmp_path / "new"
    assert (tmp_path / "new").is_dir()


def test_fit_functions_equal_casadis_jit_bit_for_bit(cache, compiles, tmp_path, monkeypatch):
    """The cached step functions compute exactly what CasADi's JIT of the same expressions
    (the former path: -O2 through its shell compiler) computes."""
    from dp_model import NP, NX, load_shipped
    from dp_sysid import objective
    from dp_sysid.objective import ND

    monkeypatch.chdir(tmp_path)                 # CasADi's JIT writes its files here
    objective.step_functions.cache_clear()
    objective.anchor_step_function.cache_clear()
    try:
        fc, fs, compiled = objective.step_functions()
        fa = objective.anchor_step_function()
    finally:
        objective.step_functions.cache_clear()
        objective.anchor_step_function.cache_clear()
    assert compiled and all(f.is_a("External") for f in (fc, fs, fa)) and len(compiles) == 3
    assert all("-O2" in c for c in compiles)
    jit = {"jit": True, "compiler": "shell", "jit_temp_suffix": True,
           "jit_options": {"compiler": compile_cache.find_compiler(), "flags": ["-O2"],
                           "verbose": False}}
    x, d, p, s, xn, r = objective._step_syms()
    c, S, S0 = ca.SX.sym("c"), ca.SX.sym("S", NX, NP), ca.SX.sym("S0", NX, NX)
    ref = {
        "cost": ca.Function("sysid_cost_step", [x, c, d, p, s], [xn, c + ca.sumsqr(r)], jit),
        "sens": ca.Function("sysid_sens_step", [x, S, d, p, s],
                            [xn, ca.jacobian(xn, x) @ S + ca.jacobian(xn, p), r,
                             ca.jacobian(r, x) @ S + ca.jacobian(r, p)], jit),
        "anchor": ca.Function("sysid_anchor_step", [x, S0, d, p, s],
                              [xn, ca.jacobian(xn, x) @ S0, r, ca.jacobian(r, x) @ S0], jit),
    }
    rng = np.random.default_rng(3)
    p0 = load_shipped().to_vector()
    for _ in range(20):
        pv = p0 * rng.uniform(0.9, 1.1, NP)
        xv, dv, sv = rng.normal(size=NX) * [3, 3, 10, 10], rng.normal(size=ND), rng.random(NX)
        dv[0:2] *= 0.1                                              # N m
        dv[2] = 0.0025 * rng.random()                               # s
        for name, mine, second in (("cost", fc, rng.normal()), ("sens", fs, rng.normal(size=(NX, NP))),
                                   ("anchor", fa, rng.normal(size=(NX, NX)))):
            a = [np.asarray(v) for v in mine(xv, second, dv, pv, sv)]
            b = [np.asarray(v) for v in ref[name](xv, second, dv, pv, sv)]
            assert all(np.isfinite(u).all() for u in a), name
            assert all(np.array_equal(u, v) for u, v in zip(a, b, strict=True)), name


def _run_benchmark(cwd: Path, cache: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "dp_bringup.cli", "benchmark", "--robot", "acrobot",
           "--cells", "201,203", "--trials", "1", "--duration", "20", "--jobs", "2", "-o", "out",
           "--no-startup", "--quiet"]     # no startup fit: the online one must run and compile
    env = {**os.environ, "DP_CACHE_DIR": str(cache)}
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=1500)


def _seed_nmpc_entries(cache: Path) -> None:
    """Copy the user's intact NMPC libraries (10-40 s of compiling each) into the test's cache;
    the fit's functions stay cold, so the trial workers compile them."""
    cache.mkdir()
    for e in compile_cache.cache_dir().glob("rti_*"):
        if e.is_dir() and compile_cache._verified(e):
            shutil.copytree(e, cache / e.name)


def test_parallel_benchmark_leaves_only_its_output(tmp_path):
    """Two trial workers, each identifying its cell online and compiling the fit's functions
    into a cold cache: afterwards the folder holds only ``out/``, the libraries the cache."""
    cwd, cache = tmp_path / "empty", tmp_path / "cache"
    cwd.mkdir()
    _seed_nmpc_entries(cache)
    r = _run_benchmark(cwd, cache)
    assert r.returncode == 0, r.stderr[-3000:]
    assert sorted(p.name for p in cwd.iterdir()) == ["out"]
    stray = [p for p in cwd.rglob("*") if p.name.startswith(LITTER) or p.suffix in (".c", ".o", ".so")]
    assert stray == []
    summary = json.loads((cwd / "out" / "summary.json").read_text())
    identified = [a for t in summary["trials"] for a in t.get("adaptations", [])
                  if a.get("state") == "done" and a.get("identified")]
    assert identified, "no online identification finished in the trials"
    entries = {p.name.rsplit("_", 1)[0] for p in cache.iterdir() if p.is_dir()}
    assert {"sysid_cost_step", "sysid_sens_step", "sysid_anchor_step"} <= entries
    assert any(e.startswith("rti_") for e in entries)
    assert not list(cache.glob(".build-*")) and not list(cache.glob(".trash-*"))
    assert all(compile_cache._verified(p) for p in cache.iterdir() if p.is_dir())
