"""Dependencies point one way: labctl → drivers (interfaces) ← simulators.

* runtime code in ``labctl`` never imports ``simulators``, except ``labctl.backends``, the
  one place that builds backends from a lab file;
* ``drivers`` imports neither ``simulators`` nor ``labctl`` — except ``labctl.clock``, the
  leaf module of injected time that drivers and simulators share
  (docs/decisions/0002-dependency-direction.md);
* ``simulators`` may use ``drivers`` and, of ``labctl``, only the clock and the physics.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imports_of(path: Path, *, with_names: bool = False) -> set[str]:
    """Every module ``path`` imports (absolute imports); ``with_names``: ``from a.b import c``
    also counted as ``a.b.c`` (``c`` may be a module of package ``a.b``)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            if with_names:
                out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def modules(package: str) -> dict[str, set[str]]:
    return {str(p.relative_to(ROOT)): imports_of(p) for p in sorted((ROOT / package).rglob("*.py"))}


def test_labctl_reaches_simulators_only_through_rig() -> None:
    offenders = {
        path: sorted(m for m in mods if m.split(".")[0] == "simulators")
        for path, mods in modules("labctl").items()
        if path != "labctl/backends.py"
    }
    assert {k: v for k, v in offenders.items() if v} == {}


def test_drivers_depend_on_nothing_but_the_clock() -> None:
    offenders = {
        path: sorted(
            m
            for m in mods
            if m.split(".")[0] == "simulators"
            or (m.split(".")[0] == "labctl" and m != "labctl.clock")
        )
        for path, mods in modules("drivers").items()
    }
    assert {k: v for k, v in offenders.items() if v} == {}


def test_simulators_use_only_clock_and_physics_of_labctl() -> None:
    allowed = {"labctl.clock", "labctl.physics"}
    offenders = {
        path: sorted(m for m in mods if m.split(".")[0] == "labctl" and m not in allowed)
        for path, mods in modules("simulators").items()
    }
    assert {k: v for k, v in offenders.items() if v} == {}


def test_the_clock_is_a_leaf() -> None:
    mods = imports_of(ROOT / "labctl" / "clock.py")
    assert not {m for m in mods if m.split(".")[0] in ("labctl", "drivers", "simulators")}


def _package_of(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])


def test_private_modules_are_imported_only_inside_their_package() -> None:
    """A package shows one face: its ``__init__``. ``labctl.store._writer`` and the like are
    imported only by modules of the same package (tests may look inside)."""
    offenders: dict[str, list[str]] = {}
    for top in ("labctl", "drivers", "simulators", "benchmarks"):
        for path in sorted((ROOT / top).rglob("*.py")):
            here = _package_of(path)
            bad = []
            for name in imports_of(path, with_names=True):
                parts = name.split(".")
                for i, part in enumerate(parts):
                    if part.startswith("_") and not part.startswith("__"):
                        owner = ".".join(parts[:i])
                        if here != owner and not here.startswith(owner + "."):
                            bad.append(name)
                        break
            if bad:
                offenders[str(path.relative_to(ROOT))] = sorted(bad)
    assert offenders == {}


def test_the_quality_enum_is_a_leaf() -> None:
    """Estimator, engine and store all import labctl.quality, so it imports none of them."""
    mods = imports_of(ROOT / "labctl" / "quality.py")
    assert not {m for m in mods if m.split(".")[0] in ("labctl", "drivers", "simulators")}
