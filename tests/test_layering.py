"""Imports point one way: the wire and the numerical core at the bottom, the experiment on top.

Every import of every module (also the ones inside functions) is read with `ast` and resolved to
a trailerflock module; a module may import only from its own layer or the layers below it, and
within one layer only from its own component (the agent node never imports the world node).
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Most specific prefix wins. Lower numbers are lower layers.
LAYERS = {
    "trailerflock.protocol": 0,  # the wire: keys, messages, codec, Zenoh sessions
    "trailerflock.scenario.plant_fields": 0,  # the plant-field table: imports nothing of ours
    "trailerflock.agents": 1,  # the numerical core, peer models, links and the pure Agent
    "trailerflock.scenario": 2,  # the scenario format every process reads
    "trailerflock.world": 3,  # lockstep bookkeeping, stop rules, events, the run journal
    "trailerflock.agents.node": 4,  # process shells: agent, world, router, recorder
    "trailerflock.world.node": 4,
    "trailerflock.world.router": 4,
    "trailerflock.recorder": 4,
    "trailerflock.ros2": 5,  # ROS 2 messages, the MCAP export, the bridge (the CLI runs them)
    "trailerflock.experiment": 6,  # launcher, in-process run, sweeps, plots, CLI, Python API
    "trailerflock.env": 7,  # the learning environments (PettingZoo, Gymnasium) over the experiment
    "trailerflock": 8,  # `import trailerflock`: the API, loaded lazily
}


def _package_dirs() -> dict[str, Path]:
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return {pkg: ROOT / d for pkg, d in conf["tool"]["setuptools"]["package-dir"].items()}


def modules() -> dict[str, Path]:
    """Every trailerflock module (dotted name -> file), from pyproject's package-dir."""
    found: dict[str, Path] = {}
    for pkg, folder in _package_dirs().items():
        for path in folder.glob("*.py"):
            name = pkg if path.stem == "__init__" else f"{pkg}.{path.stem}"
            found[name] = path
    return found


def layer(module: str) -> tuple[int, str]:
    """(layer, component) of a trailerflock module: the most specific LAYERS prefix."""
    best = max((p for p in LAYERS if module == p or module.startswith(p + ".")), key=len)
    return LAYERS[best], best


def imports(module: str, path: Path) -> list[tuple[int, str]]:
    """(line, imported trailerflock module) for every import in the file."""
    is_pkg = path.stem == "__init__"
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("trailerflock")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = base[: len(base) - node.level + 1]
                target = ".".join(parts + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("trailerflock"):
                continue
            known = modules()
            for alias in node.names:  # `from . import kernel` imports the module kernel
                sub = f"{target}.{alias.name}"
                out.append((node.lineno, sub if sub in known else target))
    return out


def violations() -> list[str]:
    bad = []
    for module, path in sorted(modules().items()):
        mine, comp = layer(module)
        for line, target in imports(module, path):
            theirs, tcomp = layer(target)
            if theirs > mine or (theirs == mine and tcomp != comp):
                rel = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
                bad.append(f"{rel}:{line}: {module} ({mine}) imports {target} ({theirs})")
    return bad


def test_every_module_has_a_layer_and_the_scan_sees_imports():
    mods = modules()
    assert {"trailerflock.agents.kernel", "trailerflock.world.node", "trailerflock.recorder.node",
            "trailerflock.experiment.cli", "trailerflock.scenario.format"} <= set(mods)  # fmt: skip
    found = imports("trailerflock.agents.node", mods["trailerflock.agents.node"])
    assert any(t == "trailerflock.protocol.codec" for _, t in found)
    assert any(t.startswith("trailerflock.scenario") for _, t in found)


def test_imports_point_down_the_layers():
    assert violations() == []


@pytest.mark.parametrize(
    "module, source",
    [
        ("trailerflock.agents.kernel", "from ..world import rules\n"),
        ("trailerflock.protocol.codec", "from trailerflock.agents import kernel\n"),
        ("trailerflock.agents.node", "def f():\n    from ..world.node import serve\n"),
        ("trailerflock.scenario.format", "import trailerflock.experiment.cli\n"),
    ],
)
def test_an_upward_or_sideways_import_is_caught(tmp_path, monkeypatch, module, source):
    path = tmp_path / (module.rsplit(".", 1)[1] + ".py")
    path.write_text(source)
    real = modules()
    monkeypatch.setitem(globals(), "modules", lambda: {**real, module: path})
    assert any(module in v for v in violations())
