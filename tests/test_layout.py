"""The rooms of the source tree and who may import whom, checked from the source (ast).

The rules (README, "Architecture"): the flight core imports no I/O room; adapters see
the core only through its typed values and the autopilot facts; the ground station is
not the vehicle; the lab may use everything; the plant and the field maths never import
the service. Every import counts, also the ones inside functions.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# room -> module prefixes it must not import. A prefix matches a module or its children.
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "companion.flight": ("companion.adapters", "companion.ground", "companion.lab",
                         "companion.cli", "companion.service", "sitl_plant"),
    "companion.adapters": ("companion.ground", "companion.lab", "companion.cli",
                           "companion.service", "sitl_plant"),
    "companion.ground": ("companion.flight", "companion.lab", "companion.cli",
                         "companion.service", "sitl_plant"),
    "companion.service": ("companion.ground", "companion.lab", "companion.cli", "sitl_plant"),
    "companion.config": ("companion", "sitl_plant"),
    "sitl_plant": ("companion",),
    "fields": ("companion", "sitl_plant"),
}
# What an adapter may take from the flight core: its typed values and the autopilot facts.
ADAPTER_MAY_USE = ("companion.flight.values", "companion.flight.autopilot")


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(source: str, module: str) -> list[tuple[int, str]]:
    """(line, imported module) for every import in ``source`` of ``module``, relative ones
    resolved; ``from a import b`` yields ``a.b`` too, as b may be a submodule."""
    package = module.rsplit(".", 1)[0] if "." in module else ""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            out.append((node.lineno, base))
            out += [(node.lineno, f"{base}.{a.name}") for a in node.names]
    return out


def violations(source: str, module: str) -> list[str]:
    """The broken rules in one module's source, as 'module:line imports target (why)'."""
    found = []
    for room, banned in FORBIDDEN.items():
        if not _within(module, room):
            continue
        for line, target in imports(source, module):
            for prefix in banned:
                if _within(target, prefix) and not _within(target, room):
                    found.append(f"{module}:{line} imports {target} ({room} must not use {prefix})")
    if _within(module, "companion.adapters"):
        for line, target in imports(source, module):
            if _within(target, "companion.flight") and not any(
                    _within(target, ok) or _within(ok, target) for ok in ADAPTER_MAY_USE):
                found.append(f"{module}:{line} imports {target} (adapters use only "
                             f"{', '.join(ADAPTER_MAY_USE)} of the flight core)")
    return sorted(set(found))


def _sources():
    for top in ("companion", "fields", "sitl_plant"):
        for path in sorted((ROOT / top).rglob("*.py")):
            yield path, module_name(path)


def test_every_module_keeps_to_the_rules_of_its_room():
    bad = [v for path, mod in _sources() for v in violations(path.read_text(), mod)]
    assert not bad, "\n".join(bad)


def test_the_rooms_exist_and_hold_the_code():
    rooms = {"flight", "adapters", "ground", "lab", "cli"}
    assert rooms <= {p.name for p in (ROOT / "companion").iterdir() if p.is_dir()}
    loose = sorted(p.name for p in (ROOT / "companion").glob("*.py"))
    assert loose == ["__init__.py", "__main__.py", "config.py", "service.py"], loose


def test_the_checker_sees_a_forbidden_import():
    """Each kind of breach is reported: a core module reaching for an adapter (also inside a
    function, also relative), an adapter using the core's controller, the plant importing
    the service, the fields importing the plant."""
    assert violations("from companion.adapters.link import MavlinkLink\n",
                      "companion.flight.core")
    assert violations("def f():\n    import companion.lab.demo\n", "companion.flight.control")
    assert violations("from ..adapters import link\n", "companion.flight.core")
    assert violations("from companion.flight.control import SE3Controller\n",
                      "companion.adapters.link")
    assert violations("from companion.flight import core\n", "companion.adapters.link")
    assert violations("import companion.service\n", "sitl_plant.runner")
    assert violations("from sitl_plant import Vehicle\n", "fields.field")
    # ... and what is allowed is not.
    assert not violations("from companion.flight.values import MocapPose\n"
                          "from companion.flight import values\n", "companion.adapters.link")
    assert not violations("from companion.flight.core import FlightCore\n", "companion.service")
    assert not violations("from .values import Estimate\n", "companion.flight.core")
