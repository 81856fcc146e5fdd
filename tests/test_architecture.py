"""Structure checks: no import cycles, one controller factory, the controller contract."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = sorted(p.name for p in ROOT.glob("dp_*") if (p / "__init__.py").exists())


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Every dp_* module ``path`` imports, at top level or inside functions."""
    mod = _module_name(path)
    pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    out: set[str] = set()
    tree = ast.parse(path.read_text())
    # Imports for type checkers only (``if TYPE_CHECKING:``) are not run: not edges.
    typing_only = {id(n) for blk in ast.walk(tree) if isinstance(blk, ast.If)
                   and isinstance(blk.test, ast.Name) and blk.test.id == "TYPE_CHECKING"
                   for stmt in blk.body for n in ast.walk(stmt)}
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("dp_")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("dp_"):
                out.add(target)
                out |= {f"{target}.{a.name}" for a in node.names}
    return out


def _graph() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    mods = {_module_name(p): p for p in files}
    return {m: {i for i in _imports(p) if i in mods and i != m} for m, p in mods.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (c := visit(m)):
                return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (c := visit(n)):
            return c
    return None


@pytest.mark.unit
def test_cycle_detector_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.unit
def test_no_import_cycle_between_modules():
    g = _graph()
    # A package's __init__ re-exports its modules; count only module-to-module edges.
    g = {m: {i for i in deps if not (ROOT / i.replace(".", "/") / "__init__.py").exists()}
         for m, deps in g.items()}
    assert _cycle(g) is None, _cycle(g)


@pytest.mark.unit
def test_no_import_cycle_between_packages():
    pg: dict[str, set[str]] = {p: set() for p in PACKAGES}
    for m, deps in _graph().items():
        pg[m.split(".")[0]] |= {d.split(".")[0] for d in deps} - {m.split(".")[0]}
    assert _cycle(pg) is None, _cycle(pg)
    assert pg["dp_model"] == set()                 # imported by everyone, imports nothing of ours


@pytest.mark.unit
def test_controllers_are_built_by_the_factory_only():
    """Outside dp_nmpc (whose adaptive wrapper builds its candidates' RTIs) nobody assembles a
    recovering or adaptive controller by hand."""
    offenders = []
    for pkg in PACKAGES + ["benchmarks"]:
        for p in (ROOT / pkg).rglob("*.py"):
            if pkg == "dp_nmpc":
                continue
            text = p.read_text()
            for name in ("RecoveringController(", "AdaptiveController("):
                if name in text:
                    offenders.append(f"{p.relative_to(ROOT)}: {name}")
    assert not offenders


@pytest.mark.unit
@pytest.mark.parametrize("mod", ["adaptive", "candidates", "commissioning", "factory", "interface"])
def test_adaptation_modules_stay_small(mod: str):
    assert len((ROOT / "dp_nmpc" / f"{mod}.py").read_text().splitlines()) <= 400


@pytest.mark.closed_loop
def test_every_controller_implements_the_contract():
    import dp_model
    from dp_nmpc import Controller, Diagnostics, Status
    from dp_nmpc.factory import build_controller

    p = dp_model.load_shipped()
    for kw in ({"recovery": False}, {"startup": False}, {"adaptation": True, "startup": False},
               {"startup": True}):
        c = build_controller("pendubot", params=p, **kw)
        try:
            assert isinstance(c, Controller), kw
            u, d = c.step(0.0, [0.0, 0.0, 0.0, 0.0])
            assert isinstance(d, Diagnostics) and d.status == Status.OK and u.shape == (2,)
            assert d.solve_time_s >= d.feedback_time_s > 0.0
            u, d = c.step(0.0025, [float("nan"), 0.0, 0.0, 0.0])
            assert d.status == Status.NAN_STATE and not u.any()
            # The startup controller excites first: no swing-up yet.
            assert c.record().as_dict()["swing_ups"] == (0 if kw in ({"recovery": False},
                                                                     {"startup": True}) else 1)
        finally:
            c.close()
    with pytest.raises(ValueError, match="adaptation needs recovery"):
        build_controller("pendubot", params=p, recovery=False, adaptation=True)
    with pytest.raises(ValueError, match="startup identification needs recovery"):
        build_controller("pendubot", params=p, recovery=False, startup=True)
