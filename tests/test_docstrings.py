"""Every public function and class cites its method and shows a runnable example.

Public means: in ``photostereo.__all__``, or in the ``__all__`` of a module of
photostereo/ or calibration/ whose name has no leading underscore (README, "Python
API"); a module's ``__all__`` lists what other modules, the CLI, the tests and the
benchmarks import from it. The examples themselves run as doctests
(``--doctest-modules`` in pyproject.toml).
"""

from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
import tomllib
from pathlib import Path

import pytest

import photostereo
import photostereo.calibration

REPO = Path(__file__).resolve().parents[1]


def _modules() -> list[str]:
    names = ["photostereo"]
    for package in (photostereo, photostereo.calibration):
        names.append(package.__name__)
        names += [m.name for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".")
                  if not m.name.startswith("photostereo.cli")]
    return sorted(set(names))


MODULES = _modules()


def _is_private(module_name: str) -> bool:
    return any(part.startswith("_") for part in module_name.split("."))


def _public_objects(module_name: str) -> list[tuple[str, object]]:
    """The functions and classes of a module's ``__all__`` (constants and modules have no sections)."""
    module = importlib.import_module(module_name)
    objects = []
    for name in module.__all__:
        value = getattr(module, name)
        if inspect.isfunction(value) or inspect.isclass(value):
            objects.append((name, value))
    return objects


def _section(doc: str, title: str) -> str | None:
    """The text of a numpydoc section (``title`` underlined by dashes), or None."""
    lines = doc.splitlines()
    for i, line in enumerate(lines[:-1]):
        if line.strip() == title and set(lines[i + 1].strip()) == {"-"}:
            body = []
            for rest, underline in zip(lines[i + 2:], lines[i + 3:] + [""]):
                if rest.strip() and set(underline.strip()) == {"-"} and len(underline.strip()) >= 3:
                    break
                body.append(rest)
            return "\n".join(body)
    return None


def test_the_modules_are_found():
    assert "photostereo.estimate.select" in MODULES and "photostereo.calibration.chrome" in MODULES


@pytest.mark.parametrize("module_name", MODULES)
def test_every_module_says_what_it_exports(module_name):
    module = importlib.import_module(module_name)
    assert isinstance(getattr(module, "__all__", None), (list, tuple)), f"{module_name} has no __all__"
    missing = [name for name in module.__all__ if not hasattr(module, name)]
    assert not missing, f"{module_name}.__all__ names what it does not have: {missing}"



def _imported_names() -> dict[tuple[str, str], set[str]]:
    """``(module, name)`` of each ``from photostereo... import name`` in the repository's code, with
    the files that import it from outside the module (relative imports resolved; photostereo.cli
    is the cli/ folder, photostereo.calibration the calibration/ folder)."""
    installed_as = {"cli": ["photostereo", "cli"], "calibration": ["photostereo", "calibration"]}
    imported: dict[tuple[str, str], set[str]] = {}
    for folder in ("photostereo", "cli", "calibration", "tests", "benchmarks"):
        for path in (REPO / folder).rglob("*.py"):
            relative = path.relative_to(REPO).with_suffix("").parts
            dotted = installed_as.get(relative[0], [relative[0]]) + list(relative[1:])
            package = dotted[:-1]  # __init__ or not, a relative import starts from the folder
            for node in ast.walk(ast.parse(path.read_text())):
                if not isinstance(node, ast.ImportFrom):
                    continue
                if node.level:
                    base = package[:len(package) - node.level + 1]
                    module = ".".join(base + ([node.module] if node.module else []))
                else:
                    module = node.module or ""
                if module.startswith("photostereo") and ".".join(dotted) != module:
                    for alias in node.names:
                        imported.setdefault((module, alias.name), set()).add(str(path.relative_to(REPO)))
    return imported


def _is_module(name: str) -> bool:
    try:
        importlib.import_module(name)
    except ImportError:
        return False
    return True


def test_what_other_modules_import_is_in_the_modules_all():
    # A function, class or constant defined in the module (not one it imports itself), and not
    # private: what a merge adds without its __all__ entry, and so without the sections above.
    missing = []
    for (module_name, name), files in sorted(_imported_names().items()):
        if name.startswith("_") or module_name.startswith("photostereo.cli") or _is_module(f"{module_name}.{name}"):
            continue
        module = importlib.import_module(module_name)
        value = getattr(module, name, None)
        defined_elsewhere = (inspect.isfunction(value) or inspect.isclass(value)) and value.__module__ != module_name
        if defined_elsewhere or name in getattr(module, "__all__", ()):
            continue
        missing.append(f"{module_name}.{name} (imported by {', '.join(sorted(files))})")
    assert not missing, "not in their module's __all__: " + "; ".join(missing)


@pytest.mark.parametrize("module_name", [m for m in MODULES if not _is_private(m)])
def test_every_public_name_has_references_and_examples(module_name):
    lacking = []
    for name, value in _public_objects(module_name):
        doc = inspect.getdoc(value) or ""
        references = _section(doc, "References")
        examples = _section(doc, "Examples")
        if not references or not references.strip():
            lacking.append(f"{name}: no References")
        if examples is None or ">>> " not in examples:
            lacking.append(f"{name}: no runnable Examples")
    assert not lacking, f"{module_name}: " + "; ".join(lacking)


def test_the_test_command_runs_the_examples():
    options = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert "--doctest-modules" in options["addopts"].split()
    assert {"tests", "photostereo", "calibration"} <= set(options["testpaths"])
