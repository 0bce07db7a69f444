"""The installed package: every recipe is a command that starts from any folder, the package list in
pyproject.toml names every package folder, every public name the package exports imports, and no recipe imports
another (they share modules beside them, and start each other as commands)."""

import ast
import importlib
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SCRIPTS = PYPROJECT["project"]["scripts"]
RECIPES = ROOT / "recipes"


def recipe_scripts() -> set[str]:
    """The recipes: the modules in recipes/ that run as a script."""
    return {path.stem for path in RECIPES.glob("*.py") if 'if __name__ == "__main__":' in path.read_text()}


def test_every_recipe_is_an_installed_command():
    assert {target.split(":")[0].removeprefix("kf_recipes.") for target in SCRIPTS.values()} == recipe_scripts()
    assert all(name == "kf-" + target.split(":")[0].removeprefix("kf_recipes.").replace("_", "-")
               for name, target in SCRIPTS.items())


@pytest.mark.parametrize("command", ["kf-pipeline", "kf-train-online", "kf-benchmark"])
def test_installed_commands_start_from_outside_the_repository(command, tmp_path):
    executable = Path(sys.executable).parent / command
    done = subprocess.run([str(executable), "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": ""})
    assert done.returncode == 0, done.stderr
    assert "--config" in done.stdout and "usage" in done.stdout.lower()


def test_the_package_list_names_every_package_folder():
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    places = PYPROJECT["tool"]["setuptools"]["package-dir"]
    found = {"kf_recipes"}
    for top, folder in (("kf_torchrl", ROOT / "kf_torchrl"), ("kf_lab", ROOT / places["kf_lab"]),
                        ("kf_robot", ROOT / places["kf_robot"])):
        found |= {".".join((top, *init.parent.relative_to(folder).parts)) for init in folder.rglob("__init__.py")}
    assert listed == found


@pytest.mark.parametrize("package", ["kf_torchrl.data", "kf_torchrl.distributed", "kf_torchrl.encoders",
                                     "kf_torchrl.hil", "kf_torchrl.keyframes", "kf_torchrl.modules",
                                     "kf_torchrl.objectives", "kf_torchrl.record", "kf_torchrl.transforms", "kf_lab",
                                     "kf_robot"])
def test_every_public_name_imports(package):
    module = importlib.import_module(package)
    missing = [name for name in module.__all__ if not hasattr(module, name)]
    assert module.__all__ and not missing


def test_no_recipe_imports_another():
    scripts = recipe_scripts()
    for script in sorted(scripts):
        tree = ast.parse((RECIPES / f"{script}.py").read_text())
        imported = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                imported |= {alias.name.split(".")[-1] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                parts = node.module.split(".")
                imported |= {parts[-1]} | ({alias.name for alias in node.names} if parts == ["kf_recipes"] else set())
        assert not imported & (scripts - {script}), f"recipes/{script}.py imports {imported & scripts}"
