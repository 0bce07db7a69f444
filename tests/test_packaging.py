"""The installed package: every recipe is a command that starts from any folder, the package list in
pyproject.toml names every package folder, and no recipe imports
another, nor a benchmark a recipe (they share modules beside them, and start recipes as commands)."""

import ast
import os
import subprocess
import sys
import tomllib
from importlib.metadata import entry_points
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SCRIPTS = PYPROJECT["project"]["scripts"]
RECIPES = ROOT / "recipes"


def recipe_scripts() -> set[str]:
    """The recipes: the modules in recipes/ that run as a script."""
    return {path.stem for path in RECIPES.glob("*.py") if 'if __name__ == "__main__":' in path.read_text()}


def test_every_recipe_is_an_installed_command():
    assert {target.split(":")[0].removeprefix("kf_recipes.") for target in SCRIPTS.values()} == recipe_scripts()
    assert all(
        name == "kf-" + target.split(":")[0].removeprefix("kf_recipes.").replace("_", "-")
        for name, target in SCRIPTS.items()
    )


def test_every_command_resolves_and_one_starts_from_outside_the_repository(tmp_path):
    commands = {ep.name: ep for ep in entry_points(group="console_scripts") if ep.name in SCRIPTS}
    assert set(commands) == set(SCRIPTS)
    assert all(callable(ep.load()) for ep in commands.values())
    executable = Path(sys.executable).parent / "kf-train-online"
    done = subprocess.run(
        [str(executable), "--help"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": ""},
    )
    assert done.returncode == 0, done.stderr
    assert "--config" in done.stdout and "--task" in done.stdout


def test_the_package_list_names_every_package_folder():
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    places = PYPROJECT["tool"]["setuptools"]["package-dir"]
    found = {"kf_recipes"}
    for top, folder in (
        ("kf_torchrl", ROOT / "kf_torchrl"),
        ("kf_lab", ROOT / places["kf_lab"]),
        ("kf_robot", ROOT / places["kf_robot"]),
    ):
        found |= {".".join((top, *init.parent.relative_to(folder).parts)) for init in folder.rglob("__init__.py")}
    assert listed == found


def imported_names(path: Path) -> set[str]:
    """The modules a file imports (their last part), and the names it imports from ``kf_recipes`` itself."""
    imported = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            imported |= {alias.name.split(".")[-1] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            parts = node.module.split(".")
            imported |= {parts[-1]} | ({alias.name for alias in node.names} if parts == ["kf_recipes"] else set())
    return imported


def test_no_recipe_imports_another():
    scripts = recipe_scripts()
    for script in sorted(scripts):
        imported = imported_names(RECIPES / f"{script}.py")
        assert not imported & (scripts - {script}), f"recipes/{script}.py imports {imported & scripts}"


def test_no_benchmark_imports_a_recipe():
    """The benchmarks run recipes as commands (``run_recipe``) and import only the shared modules beside them."""
    scripts = recipe_scripts()
    for path in sorted((ROOT / "benchmarks").glob("*.py")):
        imported = imported_names(path)
        assert not imported & scripts, f"benchmarks/{path.name} imports {imported & scripts}"


def test_a_recipe_renders_on_a_headless_machine_without_mujoco_gl_set():
    module = "kf_recipes.train_online"
    """The envs set MUJOCO_GL before anything imports mujoco, whatever the recipe imports first."""
    code = (
        f"import {module}, kf_lab, gymnasium as gym\n"
        "env = gym.make(kf_lab.ENV_IDS['tip_attachment'], image_size=16, wrist_image_size=16)\n"
        "print(env.reset(seed=0)[0]['image'].shape)\n"
        "env.close()"
    )
    environment = {key: value for key, value in os.environ.items() if key != "MUJOCO_GL"}
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=environment, cwd=ROOT
    )
    assert done.returncode == 0 and "(16, 16, 3)" in done.stdout, done.stderr[-2000:]
