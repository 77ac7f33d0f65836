"""The package's layers: every import points downwards, and no module imports itself back (docs/architecture.md)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "mvcap"

#: Rank of each layer; a module may import modules of a lower rank, or of its own sub-package.
LAYERS: dict[str, int] = {
    "errors": 0,
    "files": 1, "progress": 1, "validate": 1,
    "outputs": 1.5,  # the output rules read earlier outputs with files' bounded parsers
    "geometry": 2,
    "hand": 3,
    "formats": 4,
    "calibration": 5, "detection": 5, "viz": 5,
    "sim": 6,
    "pipeline": 7,
    "cli": 8, "__main__": 8,
}
MAX_LINES = 1000


def _modules() -> dict[str, Path]:
    return {".".join(("mvcap", *p.relative_to(PACKAGE).with_suffix("").parts)).removesuffix(".__init__"): p
            for p in PACKAGE.rglob("*.py")}


def _imports(path: Path, module: str) -> set[str]:
    """Every mvcap module ``module`` imports, at module level or inside functions."""
    found: set[str] = set()
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("mvcap")}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parents = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parents + ([base] if base else []))
            if base.startswith("mvcap"):
                found |= {f"{base}.{a.name}" for a in node.names} | {base}
    modules = _modules()
    return {name for name in found if name in modules and name != module}


def _layer(module: str) -> tuple[str, int] | None:
    parts = module.split(".")
    if len(parts) == 1:
        return None  # the package's own __init__: lazy entry points over everything
    return parts[1], LAYERS[parts[1]]


def test_every_module_belongs_to_a_layer() -> None:
    unknown = sorted(m for m in _modules() if m != "mvcap" and m.split(".")[1] not in LAYERS)
    assert not unknown, f"modules outside every layer of LAYERS: {unknown}"


def test_imports_point_downwards() -> None:
    wrong = []
    for module, path in _modules().items():
        own = _layer(module)
        if own is None:
            continue
        for imported in _imports(path, module):
            other = _layer(imported)
            if other is None:
                continue  # mvcap.__version__
            same_wing = other[0] == own[0]
            if not same_wing and other[1] >= own[1]:
                wrong.append(f"{module} ({own[0]}) imports {imported} ({other[0]})")
    assert not wrong, "upward or sideways imports:\n" + "\n".join(sorted(wrong))


def test_no_import_cycles() -> None:
    modules = _modules()
    graph = {m: {i for i in _imports(p, m) if i != "mvcap" and not m.startswith(i + ".")} for m, p in modules.items()}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append([*path[path.index(nxt):], nxt] if nxt in path else [node, nxt])
            elif nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


@pytest.mark.parametrize("path", sorted(PACKAGE.rglob("*.py")), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_module_past_a_thousand_lines(path: Path) -> None:
    n_lines = len(path.read_text().splitlines())
    assert n_lines <= MAX_LINES, f"{path.relative_to(PACKAGE)}: {n_lines} lines (split it into named parts)"


def test_notebook_entry_points_import_from_the_package() -> None:
    import mvcap

    for name in mvcap.__all__:
        assert getattr(mvcap, name) is not None, name
    assert {"Session", "load_rig", "load_pipeline", "process_session", "calibrate_boards", "HandModel",
            "forward_kinematics"} <= set(mvcap.__all__)


def test_the_wheel_lists_every_sub_package() -> None:
    import tomllib

    listed = set(tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {".".join(("mvcap", *p.parent.relative_to(PACKAGE).parts)) for p in PACKAGE.rglob("__init__.py")}
    assert listed - {"mvcap.default_pipelines"} == folders
