"""Two robustness runs of the same trials, compared trial by trial (``dp-bringup robustness-diff``).

A lock-step trial is deterministic but chaotic: any change to a marginal trajectory flips some
draws either way, so a count that moves by a few of 200 says little (decisions 0052, 0059).
This pairs each trial of the runs *before* with the same trial *after* (same robot, family,
name, seed and perturbation), counts the draws gained and lost, and gives the exact two-sided
sign test of the flips: the chance of a split at least this uneven if each flip were a coin.
With ``ablation`` the runs *after* are the same Monte Carlo draws with some families left
nominal (``dp-bringup robustness --mc-nominal``): trials pair by robot, family, index and
seed, and each perturbation after must be the one before with knobs removed, none changed.
Then "gained" counts the trials those families had lost.
Pure library (no rclpy); ``main`` is the command.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: the judged outcomes of a trial (robustness.json fields)
METRICS = ("success", "first_attempt")


def load_trials(path: str | Path) -> list[dict[str, Any]]:
    """The trials of a ``dp-bringup robustness`` run: its folder or its ``robustness.json``."""
    p = Path(path)
    f = p / "robustness.json" if p.is_dir() else p
    try:
        data = json.loads(f.read_text())
    except FileNotFoundError:
        raise ValueError(f"{f}: no such file (a robustness run folder or its robustness.json)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{f}: not a readable robustness.json ({e})") from None
    trials = data.get("trials") if isinstance(data, dict) else None
    if not isinstance(trials, list) or not trials:
        raise ValueError(f"{f}: field 'trials' missing or empty")
    for i, t in enumerate(trials):
        for k in ("robot", "family", "name", "seed", "perturbation", *METRICS):
            if k not in t:
                raise ValueError(f"{f}: trials[{i}] has no field {k!r}")
    return trials


def sign_test_p(gained: int, lost: int) -> float:
    """Exact two-sided sign test: P(a split at least as uneven as gained : lost | fair coin)."""
    n, k = gained + lost, min(gained, lost)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def _key(t: dict[str, Any], ablation: bool = False) -> tuple[str, str, str, int]:
    if ablation:
        return (str(t["robot"]), str(t["family"]), str(t["index"]), int(t["seed"]))
    return (str(t["robot"]), str(t["family"]), str(t["name"]), int(t["seed"]))


def _ablated(before: dict[str, Any], after: dict[str, Any]) -> bool:
    """``after`` is ``before`` with knobs removed and none added or changed."""
    return all(k in before and before[k] == v for k, v in after.items())


def compare(before: Sequence[str | Path], after: Sequence[str | Path], ablation: bool = False
            ) -> list[dict[str, Any]]:
    """Rows per (robot, family, metric) over the pairs ``before[i]`` / ``after[i]``: trials,
    before and after counts, gained, lost, sign-test p. Raises ValueError (naming the files and
    the trial) where a pair's trials differ (``ablation``: where a perturbation after is not the
    one before with knobs removed)."""
    if len(before) != len(after) or not before:
        raise ValueError(f"{len(before)} runs before and {len(after)} after: give them in pairs")
    counts: dict[tuple[str, str, str], dict[str, int]] = {}
    for fb, fa in zip(before, after, strict=True):
        tb, ta = load_trials(fb), load_trials(fa)
        if ablation and any("index" not in t for t in (*tb, *ta)):
            raise ValueError(f"{fb} / {fa}: --ablation pairs trials by their 'index', and a trial has none")
        by_a = {_key(t, ablation): t for t in ta}
        keys_b = {_key(t, ablation) for t in tb}
        if len(by_a) != len(ta) or len(keys_b) != len(tb):
            raise ValueError(f"{fb} / {fa}: a trial appears twice")
        if set(by_a) != keys_b:
            odd = sorted(keys_b ^ set(by_a))
            raise ValueError(f"{fb} / {fa}: not the same trials ({len(odd)} in one run only, "
                             f"e.g. {odd[0][2]!r})")
        for t in tb:
            u = by_a[_key(t, ablation)]
            if ablation and not _ablated(t["perturbation"], u["perturbation"]):
                raise ValueError(f"{fb} / {fa}: trial {t['index']} ({t['robot']}) after is not the "
                                 f"draw before with knobs left out: {t['perturbation']} against "
                                 f"{u['perturbation']}")
            if not ablation and t["perturbation"] != u["perturbation"]:
                raise ValueError(f"{fb} / {fa}: trial {t['name']} ({t['robot']}) has other "
                                 f"perturbations: {t['perturbation']} against {u['perturbation']}")
            for m in METRICS:
                c = counts.setdefault((t["robot"], t["family"], m),
                                      {"trials": 0, "before": 0, "after": 0, "gained": 0, "lost": 0})
                b, a = bool(t[m]), bool(u[m])
                c["trials"] += 1
                c["before"] += b
                c["after"] += a
                c["gained"] += a and not b
                c["lost"] += b and not a
    return [{"robot": r, "family": f, "metric": m, **c, "p": sign_test_p(c["gained"], c["lost"])}
            for (r, f, m), c in sorted(counts.items())]


def format_rows(rows: list[dict[str, Any]]) -> str:
    head = (f"{'robot':<9s} {'family':<14s} {'metric':<14s} {'before':>9s} {'after':>9s} "
            f"{'gained':>6s} {'lost':>5s} {'sign test p':>11s}")
    lines = [head]
    for r in rows:
        n = r["trials"]
        lines.append(f"{r['robot']:<9s} {r['family']:<14s} {r['metric']:<14s} "
                     f"{r['before']:>4d}/{n:<4d} {r['after']:>4d}/{n:<4d} {r['gained']:>6d} "
                     f"{r['lost']:>5d} {r['p']:>11.3f}")
    return "\n".join(lines)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("robustness-diff", help="compare two robustness runs trial by trial")
    p.add_argument("--before", nargs="+", required=True, metavar="RUN",
                   help="robustness run folders (or robustness.json files) before the change")
    p.add_argument("--after", nargs="+", required=True, metavar="RUN",
                   help="the same runs after it, in the same order")
    p.add_argument("--ablation", action="store_true",
                   help="the runs after are the same Monte Carlo draws with families left nominal "
                        "(robustness --mc-nominal): pair by index and seed")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")


def diff_main(a: argparse.Namespace) -> int:
    try:
        rows = compare(a.before, a.after, a.ablation)
    except ValueError as e:
        raise SystemExit(f"dp-bringup robustness-diff: {e}") from None
    print(json.dumps(rows, indent=1) if a.json else format_rows(rows))
    return 0


__all__ = ["METRICS", "compare", "format_rows", "load_trials", "sign_test_p"]
