"""The package's layers (docs/architecture.md): every module imports only from its own package
or from packages of a lower layer, never upward or sideways."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "mhch"

# Lower number = lower layer. Packages on one layer do not import each other.
LAYERS: dict[str, int] = {
    "": 0,  # the mhch package itself (its version)
    "atomic": 0,
    "validation": 0,  # pydantic errors as messages
    "data": 1,
    "models": 2,
    "text": 2,
    "cem": 3,
    "evaluation": 3,
    "catalog": 4,
    "training": 5,
    "serving": 6,
    "experiments": 6,
    "cli": 7,
    "__main__": 8,  # python -m mhch: the command line's other door
    "api": 7,  # the Python API: the library's entry points for a program, as cli is for a shell
    "metrics": 7,  # mhch.metrics: the API's name for mhch.evaluation.metrics
}

# The package's __init__ is the API's front door: it may look up mhch.api (lazily, on first
# attribute access), nothing else above it.
FACADE_IMPORTS = {"mhch.api"}


def _package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _imports(source: Path) -> set[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(source.read_text())):  # lazy imports inside functions too
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return {name for name in found if name == "mhch" or name.startswith("mhch.")}


def test_every_package_has_a_layer() -> None:
    packages = {
        p.stem if p.is_file() else p.name for p in PACKAGE.iterdir() if p.suffix == ".py" or p.is_dir()
    }
    packages -= {"__init__", "__pycache__"}
    assert packages == set(LAYERS) - {""}


def test_no_module_imports_upward_or_sideways() -> None:
    wrong = []
    for source in sorted(PACKAGE.rglob("*.py")):
        relative = source.relative_to(PACKAGE).with_suffix("")
        own = relative.parts[0] if len(relative.parts) > 1 or relative.name != "__init__" else ""
        for name in _imports(source):
            if relative.name == "__init__" and own == "" and name in FACADE_IMPORTS:
                continue
            other = _package(name)
            if other != own and LAYERS[other] >= LAYERS[own]:
                wrong.append(f"{relative} imports {name}")
    assert not wrong, wrong


def test_importing_mhch_loads_no_torch() -> None:
    """`import mhch` (and so `mhch --help`) stays light: the API is imported on first use."""
    import subprocess
    import sys

    code = "import sys, mhch; mhch.__version__; print('torch' in sys.modules, 'mhch.api' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
