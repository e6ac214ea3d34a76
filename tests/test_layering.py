"""One direction of dependence: drivers knows bytes and python-can; sim_bus never imports the
daemon's cycle; the numeric core knows no bus, clock or cycle; nothing on the cycle's path imports
a tool; the rtdaemon package has no import cycle."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ROOMS = ("core", "cycle", "fieldbus", "audit", "tools")


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            if node.level:
                pkg = ".".join(path.relative_to(ROOT).with_suffix("").parts[: -node.level])
                names.add(f"{pkg}.{node.module}")
            else:
                names.add(node.module)
    return names


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@pytest.mark.parametrize(
    "path",
    sorted((ROOT / "sim_bus").rglob("*.py")),
    ids=lambda p: str(p.relative_to(ROOT / "sim_bus")),
)
def test_sim_bus_never_imports_the_daemon_cycle(path):
    assert not {
        m
        for m in _imports(path)
        if m.startswith(("rtdaemon.cycle", "rtdaemon.tools", "rtdaemon.fieldbus"))
    }


@pytest.mark.parametrize(
    "path", sorted((ROOT / "rtdaemon" / "core").glob("*.py")), ids=lambda p: p.name
)
def test_the_numeric_core_knows_no_bus_clock_or_cycle(path):
    imported = _imports(path)
    assert not {m for m in imported if m.split(".")[0] in ("can", "drivers", "sim_bus")}
    assert not {
        m
        for m in imported
        if m.startswith(("rtdaemon.cycle", "rtdaemon.fieldbus", "rtdaemon.audit", "rtdaemon.tools"))
    }


@pytest.mark.parametrize("room", ["core", "cycle", "fieldbus", "audit"])
def test_nothing_on_the_cycles_path_imports_a_tool(room):
    for path in (ROOT / "rtdaemon" / room).glob("*.py"):
        assert not {m for m in _imports(path) if m.startswith("rtdaemon.tools")}, path


def test_rtdaemon_is_grouped_into_rooms():
    flat = sorted(p.name for p in (ROOT / "rtdaemon").glob("*.py"))
    # beside the rooms only what every room uses: the config, the software's identity, the
    # JSON conversion and the choice of compiled kernel or reference (core, fieldbus, audit)
    assert flat == ["__init__.py", "config.py", "identity.py", "jsonsafe.py", "kernels.py"]
    for room in ROOMS:
        assert (ROOT / "rtdaemon" / room / "__init__.py").exists()


def test_no_import_cycle_in_rtdaemon():
    graph = {}
    for path in (ROOT / "rtdaemon").rglob("*.py"):
        mod = _module_name(path)
        graph[mod] = {m for m in _imports(path) if m.startswith("rtdaemon")} - {mod}

    def resolve(name):  # "rtdaemon.audit" means its __init__; a missing name is not ours
        return name if name in graph else None

    state: dict[str, int] = {}

    def visit(node, stack):
        state[node] = 1
        for dep in sorted(graph[node]):
            dep = resolve(dep)
            if dep is None or dep == node:
                continue
            # a package's __init__ re-exporting its own modules is not a cycle
            if dep.startswith(node + ".") or node.startswith(dep + "."):
                continue
            if state.get(dep) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*stack, node, dep]))
            if dep not in state:
                visit(dep, [*stack, node])
        state[node] = 2

    for mod in sorted(graph):
        if mod not in state:
            visit(mod, [])


def test_one_factory_for_the_audit_trail():
    """Every run's trail comes from AuditTrail.from_config (the audit package's own create()
    behind it): nobody else builds one by hand."""
    for path in (ROOT / "rtdaemon").rglob("*.py"):
        if path.parent.name == "audit":
            continue
        text = path.read_text()
        assert "AuditTrail.create(" not in text and "AuditTrail(" not in text, path
        assert "def open_trail" not in text, path
