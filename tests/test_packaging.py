"""The project installs what it imports, and CI runs the README's test command.

CI once passed only because the machine already had a package (beartype) that no
extra declared. These tests read the project's own files, so a new import without a
declared distribution fails here on any machine, not only on a fresh one.
"""

from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Extras that the README's test command installs (command 2) or that code imports
#: optionally behind a guard (fast, onednn).
EXTRAS = ("test", "torch", "fast", "onednn")


def _normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _declared() -> set[str]:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    specs = list(meta["dependencies"])
    for extra in EXTRAS:
        specs += meta["optional-dependencies"][extra]
    return {_normalise(re.match(r"[A-Za-z0-9_.\-]+", s).group(0)) for s in specs}


def _first_party() -> set[str]:
    names = {"jpanocal"}
    for folder in ("tests", "experiments"):
        names |= {p.stem for p in (ROOT / folder).glob("*.py")}
    return names


def _imported_modules() -> dict[str, str]:
    """Top-level third-party modules imported anywhere in the library, tests and
    experiments, each with one file that imports it."""
    files = [*(ROOT / "jpanocal").rglob("*.py"), *(ROOT / "tests").glob("*.py")]
    files += (ROOT / "experiments").glob("*.py")
    skip = set(sys.stdlib_module_names) | _first_party()
    found: dict[str, str] = {}
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top not in skip:
                    found.setdefault(top, str(path.relative_to(ROOT)))
    return found


def test_every_imported_package_is_declared():
    declared = _declared()
    dists = importlib.metadata.packages_distributions()
    # Modules that a declared distribution brings in as its own dependency.
    transitive = {"jaxlib": "jax"}
    # Distributions whose module is a compiled extension only: Python 3.11's
    # packages_distributions() infers top-level names from .py files alone.
    extension_only = {"OpenEXR": "openexr"}
    missing = []
    for module, where in sorted(_imported_modules().items()):
        providers = {_normalise(d) for d in dists.get(module, [])}
        if module in transitive:
            providers.add(transitive[module])
        if module in extension_only:
            providers.add(extension_only[module])
        if not providers & declared:
            missing.append(f"{module} (imported in {where}; provided by {sorted(providers)})")
    assert not missing, "imported but declared in no dependency or extra: " + ", ".join(missing)


def test_the_annotation_hook_typechecker_is_imported_explicitly():
    # The jaxtyping hook names its typechecker as a string ("beartype.beartype"),
    # which an import scan cannot see; the smoke script imports it as a module too.
    src = (ROOT / "tests" / "annotation_smoke.py").read_text()
    hooked = re.findall(r"install_import_hook\([^)]*\"(\w+)\.", src)
    assert hooked, "annotation_smoke.py no longer installs the hook"
    for module in hooked:
        assert re.search(rf"^import {module}\b", src, re.M), module


def _readme_test_command() -> str:
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", readme, re.S)
    commands = [ln for b in blocks for ln in b.splitlines() if ln and not ln.startswith("#")]
    tests = [c for c in commands if "pytest" in c]
    assert len(tests) == 1, f"expected one test command in README.md, got {tests}"
    return tests[0]


def test_ci_runs_the_readme_command_in_a_fresh_venv():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    command = _readme_test_command()
    assert command in ci, f"{command!r} is not a line of .ci/run"
    venv_at = next(i for i, ln in enumerate(ci) if "python3 -m venv" in ln)
    activate_at = next(i for i, ln in enumerate(ci) if "/bin/activate" in ln)
    assert venv_at < activate_at < ci.index(command)
    assert "--system-site-packages" not in "\n".join(ci)
