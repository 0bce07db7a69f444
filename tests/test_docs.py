"""The documentation: every public class has a runnable example (the doctests run them), the API reference builds
from the docstrings, the architecture page names files that exist, and the pages' relative links reach files."""

import importlib
import inspect
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = [
    "kf_torchrl.data",
    "kf_torchrl.distributed",
    "kf_torchrl.encoders",
    "kf_torchrl.hil",
    "kf_torchrl.keyframes",
    "kf_torchrl.modules",
    "kf_torchrl.objectives",
    "kf_torchrl.record",
    "kf_torchrl.transforms",
    "kf_lab",
    "kf_robot",
]


def public_classes():
    for package in PACKAGES:
        module = importlib.import_module(package)
        for name in module.__all__:
            if inspect.isclass(getattr(module, name)):
                yield package, name, getattr(module, name)


@pytest.mark.parametrize("package", PACKAGES)
def test_every_public_name_imports(package):
    """What user code imports from each package today (its ``__all__``) is there."""
    module = importlib.import_module(package)
    missing = [name for name in module.__all__ if not hasattr(module, name)]
    assert module.__all__ and not missing


def test_every_public_class_has_a_runnable_example():
    missing = [f"{package}.{name}" for package, name, cls in public_classes() if ">>>" not in (cls.__doc__ or "")]
    assert not missing, f"public classes without an Examples: block: {missing}"


def test_the_api_reference_builds_and_covers_every_public_class(tmp_path):
    pytest.importorskip("pdoc")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pdoc",
            "--docformat",
            "google",
            "-o",
            str(tmp_path),
            "kf_torchrl",
            "kf_lab",
            "kf_robot",
        ],
        check=True,
        capture_output=True,
        cwd=ROOT,
    )
    for package, name, _ in public_classes():
        page = tmp_path.joinpath(*package.split(".")).with_suffix(".html")
        assert f'id="{name}"' in page.read_text(), f"{package}.{name} is not in {page.name}"


def test_the_architecture_page_names_files_that_exist():
    text = (ROOT / "docs" / "architecture.md").read_text()
    paths = set(re.findall(r"`((?:kf_torchrl|recipes|envs|notebooks)/[\w/.*]+)`", text))
    assert paths
    for path in paths:
        assert list(ROOT.glob(path)), f"docs/architecture.md names {path}, which does not exist"


def test_every_relative_link_of_the_pages_reaches_a_file():
    pages = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]
    pages += sorted((ROOT / "results").rglob("README.md"))
    broken = []
    for page in pages:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            path = target.split("#")[0]
            if path and not re.match(r"[a-z]+://|mailto:", path) and not (page.parent / path).exists():
                broken.append(f"{page.relative_to(ROOT)} -> {target}")
    assert not broken, broken
