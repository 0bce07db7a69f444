import importlib

import pytest


@pytest.fixture
def recipe():
    """Imports a recipe by name from the installed recipes package (``kf_recipes``, the folder recipes/)."""
    return lambda name: importlib.import_module(f"kf_recipes.{name}")
