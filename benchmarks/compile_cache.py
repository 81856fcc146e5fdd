"""Setup time of an online identification: building the fit's compiled step functions.

Each sample is a fresh interpreter (as a trial worker or an identification process is) timing
``dp_sysid.objective.build_step_functions()`` alone (imports excluded), in three ways:

- ``casadi-jit``: CasADi's own JIT of the same functions, the former path (compiles in every
  process; run in a temporary folder, which it litters);
- ``cold``: ``dp_model.compile_cache`` with an empty cache (compiles, then publishes);
- ``warm``: the same cache again (loads the libraries).

Prints the median and range per way. Usage:
    .venv/bin/python benchmarks/compile_cache.py [--runs 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = """
import time, casadi as ca
from dp_sysid import objective
if {jit}:
    from dp_model import compile_cache
    opts = {{"jit": True, "compiler": "shell", "jit_temp_suffix": True,
            "jit_options": {{"compiler": compile_cache.find_compiler(), "flags": ["-O2"],
                            "verbose": False}}}}
    def functions(*specs):
        return [ca.Function(n, i, o, opts) for n, i, o in specs], True
    objective._functions = functions
t0 = time.perf_counter()
assert objective.build_step_functions()
print(time.perf_counter() - t0)
"""


def _sample(way: str, cache: Path, cwd: Path) -> float:
    env = {**os.environ, "DP_CACHE_DIR": str(cache)}
    code = CHILD.format(jit=way == "casadi-jit")
    out = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, check=True,
                         capture_output=True, text=True).stdout
    return float(out.split()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    a = ap.parse_args()
    times: dict[str, list[float]] = {"casadi-jit": [], "cold": [], "warm": []}
    with tempfile.TemporaryDirectory(prefix="compile_cache_bench_") as tmp:
        cwd = Path(tmp) / "cwd"
        cwd.mkdir()
        for k in range(a.runs):
            cache = Path(tmp) / f"cache{k}"
            times["casadi-jit"].append(_sample("casadi-jit", cache, cwd))
            times["cold"].append(_sample("cold", cache, cwd))
            times["warm"].append(_sample("warm", cache, cwd))
    for way, ts in times.items():
        print(f"{way:>10}: median {statistics.median(ts):.3f} s "
              f"(min {min(ts):.3f}, max {max(ts):.3f}; {len(ts)} fresh processes)")
    ratio = statistics.median(times["warm"]) / statistics.median(times["casadi-jit"])
    print(f"warm / casadi-jit: {ratio:.3f}")


if __name__ == "__main__":
    main()
