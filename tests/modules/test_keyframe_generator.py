import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from kf_torchrl.modules import (
    GeneratorConfig,
    GeneratorTargets,
    KeyframeGenerator,
    TaskEmbedding,
    load_generator,
    save_generator,
    train_generator,
)

H, DIMS = 3, (4, 2)


def synthetic(n=64, seed=0):
    """Target sequences that depend on the initial latents and on the task: a conditional problem."""
    generator = torch.Generator().manual_seed(seed)
    initial = torch.rand(n, sum(DIMS), generator=generator)
    task = torch.randint(0, 2, (n,), generator=generator)
    steps = torch.arange(1, H + 1, dtype=torch.float32)[None, :, None] / H
    targets = initial[:, None] * (1 - steps) + steps * (2 * task[:, None, None] - 1)
    return initial, targets, [("left", "right")[i] for i in task.tolist()]


def make(seed=0):
    torch.manual_seed(seed)
    config = GeneratorConfig(horizon=H, latent_dims=DIMS, width=32, layers=1, heads=2, sampling_steps=8)
    return KeyframeGenerator(config, TaskEmbedding(["left", "right"], dim=8))


def test_trains_and_samples_the_conditional_structure():
    initial, targets, instructions = synthetic()
    generator = make()
    history = train_generator(
        initial, targets, instructions, generator, steps=600, batch_size=32, lr=3e-3, log_every=100, progress=False
    )
    assert history.rows[-1]["loss"] < 0.5 * history.rows[0]["loss"]
    test_initial, test_targets, test_instructions = synthetic(32, seed=1)
    samples = generator.sample(test_initial, test_instructions, generator=torch.Generator().manual_seed(0))
    error = (samples - test_targets).pow(2).mean()
    mean_baseline = (targets.mean(0, keepdim=True) - test_targets).pow(2).mean()
    assert error < 0.3 * mean_baseline, (error, mean_baseline)


def test_target_source_module_writes_per_view_targets_for_any_batch(tmp_path):
    generator = make()
    initial, targets, instructions = synthetic(8)
    generator.fit_normalisation(initial, targets)
    path = save_generator(generator, tmp_path / "generator.pt")
    loaded = load_generator(path)
    source = GeneratorTargets(loaded, instruction="left", seed=0)
    reset = TensorDict({"image_latent": torch.rand(2, 5, 4), "wrist_image_latent": torch.rand(2, 5, 2)}, [2, 5])
    out = source(reset)
    assert out["keyframe_targets", "image_latent"].shape == (2, 5, H, 4)
    assert out["keyframe_targets", "wrist_image_latent"].shape == (2, 5, H, 2)
    again = GeneratorTargets(load_generator(path), instruction="left", seed=0)(reset.exclude("keyframe_targets"))
    torch.testing.assert_close(again["keyframe_targets"], out["keyframe_targets"])


def test_target_source_reads_the_instructions_of_each_batch_element():
    generator = make()
    reset = TensorDict({"image_latent": torch.rand(2, 4), "wrist_image_latent": torch.rand(2, 2)}, [2])

    def targets(default, instruction=None):
        td = reset.clone()
        if instruction is not None:
            td["instruction"] = instruction
        return GeneratorTargets(generator, default, samples=2, seed=0)(td)["keyframe_targets"]

    mixed = targets("left", NonTensorStack("left", "right"))
    torch.testing.assert_close(mixed[0], targets("left")[0])
    torch.testing.assert_close(mixed[1], targets("right")[1])
    assert not torch.allclose(mixed["image_latent"][1], targets("left")["image_latent"][1])
    torch.testing.assert_close(targets("left", "right"), targets("right"))  # one string for the whole batch
    with pytest.raises(ValueError, match="one string per batch element"):
        targets("left", torch.zeros(2))


@pytest.mark.parametrize(
    "field, value",
    [
        ("heads", 0),
        ("heads", -2),
        ("heads", 2.0),
        ("width", 0),
        ("layers", 0),
        ("layers", True),
        ("horizon", 0),
        ("horizon", 1.5),
        ("sampling_steps", 0),
    ],
)
def test_config_rejects_non_positive_or_non_int_sizes(field, value):
    with pytest.raises(ValueError, match=f"{field} must be a positive int, got {value!r}"):
        GeneratorConfig(**{field: value})


@pytest.mark.parametrize("dims", [(), (0, 4), (4, -1), (4.0, 4), (True, 4)])
def test_config_rejects_bad_latent_dims(dims):
    with pytest.raises(ValueError, match="latent_dims must be a non-empty tuple of positive ints"):
        GeneratorConfig(latent_dims=dims)


def test_bad_inputs():
    with pytest.raises(ValueError, match="multiple of heads"):
        GeneratorConfig(width=30, heads=4)
    generator = make()
    with pytest.raises(ValueError, match="unknown instructions"):
        generator.sample(torch.zeros(1, 6), ["juggle"])
    with pytest.raises(ValueError, match="initial latents"):
        generator.sample(torch.zeros(1, 5), ["left"])
    with pytest.raises(ValueError, match="targets must be"):
        generator.loss(torch.zeros(2, 6), torch.zeros(2, H + 1, 6), ["left"] * 2)
    with pytest.raises(ValueError, match="must match"):
        train_generator(torch.zeros(2, 6), torch.zeros(3, H, 6), ["left"] * 2, generator, steps=1)
    with pytest.raises(ValueError, match="latent keys"):
        GeneratorTargets(generator, "left", latent_keys=("image_latent",))


def test_checkpoints_carry_the_generator_marker_and_files_without_it_still_load(tmp_path):
    from dataclasses import asdict

    from kf_torchrl.checkpoints import GENERATOR_FORMAT, fingerprint_content

    generator = make()
    initial, targets, _ = synthetic(8)
    generator.fit_normalisation(initial, targets)
    marked = torch.load(save_generator(generator, tmp_path / "marked.pt", extra={"task": "t"}), weights_only=True)
    assert marked["format"] == GENERATOR_FORMAT
    assert set(marked) == {"format", "config", "instruction_encoder", "state_dict", "extra"}
    # a file as generators were saved without the marker: the same dict less "format"
    unmarked = {
        "config": asdict(generator.config),
        "instruction_encoder": generator.instruction_encoder.spec(),
        "state_dict": generator.state_dict(),
        "extra": {"task": "t"},
    }
    torch.save(unmarked, tmp_path / "unmarked.pt")
    assert fingerprint_content(marked).keys() == unmarked.keys()
    loaded, extra = load_generator(tmp_path / "unmarked.pt", return_extra=True)
    assert extra == {"task": "t"}
    noise = [torch.Generator().manual_seed(0) for _ in range(2)]
    torch.testing.assert_close(
        loaded.sample(initial, ["left"] * 8, generator=noise[0]),
        load_generator(tmp_path / "marked.pt").sample(initial, ["left"] * 8, generator=noise[1]),
    )
    torch.save({**unmarked, "other": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a kf_torchrl.keyframe_generator checkpoint"):
        load_generator(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError, match="no generator checkpoint"):
        load_generator(tmp_path / "missing.pt")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(samples=0), "samples must be a positive int, got 0"),
        (dict(samples=1.5), "samples must be a positive int, got 1.5"),
    ],
)
def test_target_source_rejects_bad_sample_counts(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GeneratorTargets(make(), "left", **kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(steps=0), "steps must be a positive int"),
        (dict(batch_size=0), "batch_size must be a positive int"),
        (dict(log_every=True), "log_every must be a positive int"),
        (dict(lr=0.0), "lr must be finite and > 0"),
    ],
)
def test_training_rejects_bad_settings(kwargs, match):
    initial, targets, instructions = synthetic(4)
    with pytest.raises(ValueError, match=match):
        train_generator(initial, targets, instructions, make(), progress=False, **kwargs)
