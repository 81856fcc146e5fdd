"""Where a result came from: the code's git commit, a hash of the configuration, the seed, and
the machine: a lock-step result repeats bit for bit on one machine, not across machines (the
closed loop amplifies the last bits of the floating-point kernels a CPU runs)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import platform
import subprocess
from functools import cache
from pathlib import Path
from typing import Any

_REPO = Path(__file__).resolve().parents[1]


@cache
def git_commit() -> str:
    """HEAD of the checkout this package runs from, "+dirty" if tracked files differ from it;
    "unknown" outside a git checkout (an installed wheel)."""
    try:
        head = subprocess.run(["git", "-C", str(_REPO), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(_REPO), "diff", "--quiet", "HEAD", "--"],
                               capture_output=True, timeout=10).returncode != 0
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


@cache
def machine() -> dict[str, Any]:
    """{cpu, simd, arch}: the CPU model and the SIMD extensions numpy dispatches to (e.g. X86_V3
    = AVX2, X86_V4 = AVX-512).  Measured 2026-12-18: the acrobot's quick robustness grid gave
    0.905 on an AVX2 AMD EPYC and 0.857 on the machine of the earlier sessions, same commit and
    seed; with numpy's AVX2 kernels disabled (NPY_DISABLE_CPU_FEATURES=X86_V3) it stayed 0.905,
    so numpy's dispatch is not the (unisolated) source."""
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as feats
        simd = [k for k in ("X86_V2", "X86_V3", "X86_V4", "AVX512_SKX", "AVX512_ICL", "AVX512_SPR",
                            "ASIMD", "SVE") if feats.get(k)]
    except ImportError:        # numpy's private module moved: say so rather than guess
        simd = ["unknown"]
    return {"cpu": cpu, "simd": simd, "arch": platform.machine()}


def describe_machine() -> str:
    """One line for reports: ``AMD EPYC, x86_64, numpy SIMD X86_V2+X86_V3``."""
    m = machine()
    return f"{m['cpu']}, {m['arch']}, numpy SIMD {'+'.join(m['simd']) or 'baseline'}"


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj


def config_sha256(config: Any) -> str:
    """sha256 of a configuration (dataclasses, dicts, lists, numbers, strings), key order free."""
    text = json.dumps(_plain(config), sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def provenance(config: Any, seed: int | None) -> dict[str, Any]:
    """{git_commit, config_sha256, seed, machine}: what reports and benchmark summaries carry."""
    return {"git_commit": git_commit(), "config_sha256": config_sha256(config), "seed": seed,
            "machine": machine()}


def controller_configs(robot: str, mode: str = "compliant", recovery: dict[str, Any] | None = None,
                       adaptation: dict[str, Any] | None = None) -> dict[str, Any]:
    """The resolved NMPC, recovery, adaptation and startup configs of ``robot`` (the robot file +
    overrides)."""
    from dp_nmpc.commissioning import load_adaptation_config
    from dp_nmpc.config import load_config
    from dp_nmpc.recovery import load_recovery_config
    from dp_nmpc.startup import load_startup_config

    return {"nmpc": load_config(robot, mode), "recovery": load_recovery_config(robot, **(recovery or {})),
            "adaptation": load_adaptation_config(robot, **(adaptation or {})),
            "startup": load_startup_config(robot)}


__all__ = ["config_sha256", "controller_configs", "describe_machine", "git_commit", "machine", "provenance"]
