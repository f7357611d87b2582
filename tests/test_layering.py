"""The layers of colloc and the one direction of their imports (docs/architecture.md, Layers).

Every module's imports are read with ``ast`` (function-level imports and
``importlib.import_module("colloc...")`` calls included, since a lazy import is still a
dependency) and each arrow must point to a lower layer or stay inside its own package. An arrow
to the same layer's other package is sideways and fails like an upward one.
"""

# redesign-fix-imports: skip (the issue's back-edges below name the modules' old paths on purpose)
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "colloc"

# The layer table, lowest first: (layer, packages). A module belongs to the longest package
# prefix that names it; ``colloc`` alone is the top package's __init__ (the version string).
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("base", ("colloc", "colloc.base")),
    ("devices | algorithms | protocol",
     ("colloc.drivers", "colloc.tracker", "colloc.fusion", "colloc.mavlink")),
    ("simulated devices", ("colloc.sim",)),
    ("runtimes: transport", ("colloc.transport",)),
    ("runtimes: hub", ("colloc.hub",)),
    ("runtimes: integrations", ("colloc.ros2", "colloc.view")),
    ("runtimes: unit", ("colloc.unit",)),
    ("experiments", ("colloc.experiments",)),
    ("benchmarks", ("colloc.bench",)),
    ("applications", ("colloc.apps",)),
    ("python -m colloc", ("colloc.__main__",)),
)
RANK = {pkg: i for i, (_, pkgs) in enumerate(LAYERS) for pkg in pkgs}


def package_of(module: str) -> str:
    """The layer-table package that ``module`` belongs to (longest matching prefix)."""
    parts = module.split(".")
    for i in range(len(parts), 0, -1):
        if ".".join(parts[:i]) in RANK:
            return ".".join(parts[:i])
    raise KeyError(f"{module}: in no layer of the table (add its package to LAYERS)")


def violations(graph: dict[str, set[str]]) -> list[str]:
    """Every arrow of ``graph`` (module -> imported modules) that points up or sideways."""
    bad = []
    for src, targets in sorted(graph.items()):
        ps = package_of(src)
        for dst in sorted(targets):
            pd = package_of(dst)
            if pd == ps or RANK[pd] < RANK[ps]:
                continue
            way = "sideways" if RANK[pd] == RANK[ps] else "upward"
            bad.append(f"{src} -> {dst} ({way}: {LAYERS[RANK[ps]][0]} -> {LAYERS[RANK[pd]][0]})")
    return bad


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _known_modules() -> set[str]:
    mods = {_module_name(p) for p in ROOT.rglob("*.py") if "generated" not in p.parts}
    mods |= {_module_name(p.with_name(p.name.split(".")[0] + ".py"))
             for p in ROOT.rglob("*.so")}  # the compiled tracker kernel
    return mods


def imports_of(path: Path, known: set[str], name: str | None = None) -> set[str]:
    """The colloc modules ``path`` (module ``name``) imports, wherever the statement sits."""
    name = name or _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # `from pkg import sub` depends on pkg.sub where sub is a module
            subs = {f"{mod}.{a.name}" for a in node.names} & known
            found |= subs or {mod}
        elif (isinstance(node, ast.Call) and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)
              and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
                  "import_module", "__import__")):
            found.add(node.args[0].value)
    return {m for m in found if m == "colloc" or m.startswith("colloc.")}


def import_graph() -> dict[str, set[str]]:
    known = _known_modules()
    return {_module_name(p): imports_of(p, known) for p in sorted(ROOT.rglob("*.py"))
            if "generated" not in p.parts}


def test_every_module_is_in_a_layer():
    for module in import_graph():
        package_of(module)  # raises for a package missing from the table


def test_imports_point_down_only():
    bad = violations(import_graph())
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_every_package_declares_its_surface_in_all():
    for init in sorted(ROOT.glob("*/__init__.py")):
        if "generated" in init.parts:
            continue
        tree = ast.parse(init.read_text())
        declared = [n for n in tree.body if isinstance(n, ast.Assign)
                    and any(getattr(t, "id", "") == "__all__" for t in n.targets)]
        assert declared, f"{init}: no __all__"
        names = ast.literal_eval(declared[0].value)
        bound = {a.asname or a.name for n in tree.body if isinstance(n, ast.ImportFrom)
                 for a in n.names}
        for name in names:
            assert (init.parent / f"{name}.py").is_file() or name in bound, \
                f"{init}: __all__ names {name!r}, which is neither a module nor imported there"


def test_benchmarks_are_imported_by_the_applications_only():
    users = {src for src, dst in import_graph().items()
             if any(package_of(d) == "colloc.bench" for d in dst)}
    assert {package_of(u) for u in users} <= {"colloc.bench", "colloc.apps"}, users


# The back-edges issue 16 found in the old layout, written in the new names of the modules at
# either end: the test must refuse each of them.
ISSUE_16_BACK_EDGES = {
    # drivers/characterize.py imported the simulator, the unit loop and the tracker
    "colloc.drivers.characterize": {"colloc.sim.rig", "colloc.unit.loop", "colloc.tracker"},
    # drivers/odometry_in.py imported the MAVLink bus
    "colloc.drivers.odometry_in": {"colloc.transport.bus"},
    # mavlink/replay.py and mavlink/benchtable.py imported the hub
    "colloc.mavlink.replay": {"colloc.hub.node"},
    "colloc.mavlink.benchtable": {"colloc.hub.node"},
    # sim/loop.py imported the unit loop, sim/benchtable.py the unit benchmark
    "colloc.sim.loop": {"colloc.unit.loop"},
    "colloc.sim.benchtable": {"colloc.bench.unit"},
    # NoiseTable lived in fusion and was used by drivers and sim
    "colloc.drivers.lidar_lite": {"colloc.fusion.noise"},
    # the hub's optional outputs imported ros2 and view, which import the hub
    "colloc.hub.node": {"colloc.ros2.node", "colloc.view.live"},
    # the tracker's re-find frames imported the unit loop
    "colloc.tracker.refind": {"colloc.unit.loop"},
}


def test_the_check_refuses_the_issue_16_back_edges():
    bad = violations(ISSUE_16_BACK_EDGES)
    assert len(bad) == sum(len(v) for v in ISSUE_16_BACK_EDGES.values()), bad
    assert "colloc.sim.loop -> colloc.unit.loop (upward: simulated devices -> runtimes: unit)" \
        in bad
    assert any(b.startswith("colloc.drivers.lidar_lite -> colloc.fusion.noise (sideways")
               for b in bad)


def test_the_check_accepts_downward_and_same_package_arrows():
    ok = {"colloc.unit.loop": {"colloc.unit.config", "colloc.tracker", "colloc.base.noise",
                               "colloc.drivers.interfaces"},
          "colloc.apps.cli": {"colloc.bench.tracker", "colloc.experiments.loop"},
          "colloc.sim.sensors": {"colloc.drivers.interfaces", "colloc.base.types"}}
    assert violations(ok) == []


def test_imports_are_read_from_function_bodies_and_import_module(tmp_path):
    src = tmp_path / "probe.py"
    src.write_text("def f():\n    from colloc.unit import loop\n    from . import noise\n"
                   "    import importlib\n    importlib.import_module('colloc.hub.node')\n")
    found = imports_of(src, _known_modules(), name="colloc.base.probe")
    assert found == {"colloc.unit.loop", "colloc.base.noise", "colloc.hub.node"}
    with pytest.raises(KeyError, match="in no layer"):
        package_of("colloc_other.x")
