"""The recipes as commands: flags from each recipe's config dataclass (tyro, as CleanRL does), and
``--config settings.json`` to start from a recorded config (a run's ``settings.json``, or a file made by
``config_to_json``), which later flags override."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path

import tyro

# What a run's settings.json records beside its config: the fingerprints of what it read, not a setting.
RECORDED_NOT_SET = ("inputs",)


def config_to_json(config) -> dict:
    """A config dataclass as JSON values (paths as strings, tuples as lists, nested configs as objects)."""
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def _convert(hint, value):
    """``value`` (JSON) as the type ``hint`` names: paths, tuples, nested configs; others as they are."""
    if value is None:
        return None
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        hint = next(arg for arg in typing.get_args(hint) if arg is not type(None))
    if dataclasses.is_dataclass(hint):
        return config_from_json(hint, value)
    if typing.get_origin(hint) is tuple:
        return tuple(_convert(typing.get_args(hint)[0], item) for item in value)
    if hint is Path:
        return Path(value)
    if hint is float:
        return float(value)
    return value


def config_from_json(config_class, values: dict):
    """The config ``config_class(**values)`` with JSON values converted back (``config_to_json``'s inverse); a
    key the config does not have is an error, not ignored.

    Examples:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class Demo:
        ...     output: Path | None = None
        ...     hidden: tuple[int, ...] = (8,)
        >>> config_from_json(Demo, {"output": "outputs/demo", "hidden": [4, 4]})
        Demo(output=PosixPath('outputs/demo'), hidden=(4, 4))
        >>> config_from_json(Demo, {"outptu": "x"})
        Traceback (most recent call last):
        ...
        ValueError: Demo has no setting ['outptu']; it has ['hidden', 'output']
    """
    hints = typing.get_type_hints(config_class)
    names = {item.name for item in dataclasses.fields(config_class)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"{config_class.__name__} has no setting {unknown}; it has {sorted(names)}")
    return config_class(**{name: _convert(hints[name], value) for name, value in values.items()})


def config_from_file(config_class, path: Path, **overrides):
    """The config a JSON file of settings records (e.g. a run's ``settings.json``, whose ``RECORDED_NOT_SET`` entries
    are not settings), with ``overrides`` set in its place."""
    values = {key: value for key, value in json.loads(Path(path).read_text()).items() if key not in RECORDED_NOT_SET}
    return config_from_json(config_class, values | overrides)


def parse(config_class, args: Sequence[str] | None = None):
    """The config from command-line ``args`` (default ``sys.argv[1:]``): tyro's flags, over the file given by
    ``--config PATH`` where there is one."""
    args = list(sys.argv[1:] if args is None else args)
    default = None
    if "--config" in args:
        at = args.index("--config")
        if at + 1 >= len(args):
            raise SystemExit("--config needs a path to a JSON file of settings")
        path = Path(args[at + 1])
        del args[at : at + 2]
        default = config_from_file(config_class, path)
    description = (config_class.__doc__ or "").strip() + (
        "\n\n--config PATH: start from the settings in a JSON file "
        "(e.g. a run's settings.json); later flags override them"
    )
    return tyro.cli(config_class, args=args, default=default, description=description)


def demos_task(demos, task: str | None) -> str:
    """The task a demo set is of: the one its metadata records, which ``task`` (a recipe's ``--task``) must match
    where both are given; ``task`` where the metadata records none.

    Examples:
        >>> from types import SimpleNamespace
        >>> demos = SimpleNamespace(path="demos", metadata={"task": "fetch_pick_and_place"})
        >>> demos_task(demos, None)
        'fetch_pick_and_place'
        >>> demos_task(SimpleNamespace(path="demos", metadata={}), None)
        Traceback (most recent call last):
        ...
        ValueError: the demos at demos do not record their task: give --task
    """
    recorded = demos.metadata.get("task")
    if task is None and recorded is None:
        raise ValueError(f"the demos at {demos.path} do not record their task: give --task")
    if task is not None and recorded not in (None, task):
        raise ValueError(f"the demos at {demos.path} are of {recorded!r}, not of --task {task!r}")
    return task or recorded


def recipe_cli(main: Callable, config_class) -> None:
    """A recipe's command: parses its config and runs ``main`` on it."""
    main(parse(config_class))


def run_recipe(name: str, settings: dict, config_file: Path) -> None:
    """Runs recipe ``name`` as a command in its own process, on ``settings`` (its config's fields as JSON values;
    those not given keep their defaults), which are kept in ``config_file`` as the record of what it was asked to
    do. A recipe that starts another runs it this way, as a shell would, rather than importing it: each recipe
    stays one script, and a failure in one is an exit code here (``RuntimeError``), not a half-imported state.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> run_recipe("collect_demos", {"task": "nope"}, folder / "collect_demos.json")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        RuntimeError: recipe collect_demos failed (exit code 1); it was started with the settings in ...
    """
    config_file.parent.mkdir(parents=True, exist_ok=True)
    config_file.write_text(json.dumps(settings, indent=1, default=str))
    done = subprocess.run([sys.executable, "-m", f"kf_recipes.{name}", "--config", str(config_file)], check=False)
    if done.returncode:
        raise RuntimeError(
            f"recipe {name} failed (exit code {done.returncode}); it was started with the settings in {config_file}"
        )
