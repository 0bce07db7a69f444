import importlib

import pytest
import torch

from kf_recipes import factories
from kf_torchrl.data import load_demos
from kf_torchrl.encoders import VQAutoencoder, VQConfig, save_checkpoint
from kf_torchrl.modules import GeneratorConfig, KeyframeGenerator, TaskEmbedding, save_generator

TASK = "tip_attachment"  # the shortest episodes
# the pipeline's artefacts at toy size: two demos and one held out, an encoder and generators after 5 steps each
TOY_ARTEFACTS = dict(demos=2, image_size=48, wrist_image_size=32, encoder_steps=5, generator_steps=5, holdout_demos=1)


@pytest.fixture
def recipe():
    """Imports a recipe by name from the installed recipes package (``kf_recipes``, the folder recipes/)."""
    return lambda name: importlib.import_module(f"kf_recipes.{name}")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """What an online run reads, at toy size and in seconds: two scripted demos, an untrained encoder and an
    untrained generator (the online recipe's machinery, not its results, is under test)."""
    run = tmp_path_factory.mktemp("artefacts") / TASK
    collect = importlib.import_module("kf_recipes.collect_demos")
    collect.main(collect.Config(task=TASK, demos=2, image_size=32, wrist_image_size=24, output=run / "demos"))
    torch.manual_seed(0)
    model = VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8, 8), latent_channels=4))
    save_checkpoint(model, run / "encoder" / "encoder.pt", extra={"task": TASK})
    instruction, dim = load_demos(run / "demos").metadata["instruction"], model.config.latent_dim
    generator = KeyframeGenerator(
        GeneratorConfig(horizon=2, latent_dims=(dim, dim), width=8, layers=1, heads=2),
        TaskEmbedding([instruction], dim=4),
    )
    centre = {view: [0.0] * dim for view in factories.VIEWS}
    save_generator(
        generator,
        factories.generator_path(run, "keyframes"),
        extra={"instruction": instruction, "latent_centre": centre},
    )
    return run


@pytest.fixture
def toy_sizes():
    """``TOY_ARTEFACTS``, the pipeline's artefact sizes at toy scale, for a config of the tests' own."""
    return dict(TOY_ARTEFACTS)


@pytest.fixture(scope="module")
def toy_artefacts(tmp_path_factory):
    """The pipeline's artefacts of ``TASK`` at toy size (two demos and one held out, an encoder and both generators
    after 5 steps each), made by its own stages; the folder that holds ``TASK``'s."""
    artefacts = importlib.import_module("kf_recipes.artefacts")
    folder = tmp_path_factory.mktemp("artefacts")
    artefacts.prepare(
        artefacts.ArtefactsConfig(
            task=TASK, **TOY_ARTEFACTS, generators=("keyframes", "uniform"), output_dir=folder / TASK
        )
    )
    return folder
