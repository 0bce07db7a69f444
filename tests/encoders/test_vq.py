"""Tests of the VQ / FSQ visual encoder: shapes, gradients, learning, dead-code restarts, checkpoints, the module."""

import copy
import pickle

import pytest
import torch
from tensordict import TensorDict

from kf_torchrl.encoders import (
    DemoTimes,
    EMAVectorQuantizer,
    LatentEncoder,
    VQAutoencoder,
    VQConfig,
    load_checkpoint,
    make_latent_encoder,
    prepare_frames,
    save_checkpoint,
    train_vq,
    usage_from_indices,
)

TINY = dict(image_size=32, hidden_channels=(16, 32), latent_channels=4, codebook_size=32)


pytestmark = pytest.mark.usefixtures("one_thread")  # tiny networks: a second thread only slows them


def squares(count: int = 16, size: int = 32, side: int = 10, seed: int = 0) -> torch.Tensor:
    """uint8 [count, size, size, 3]: a coloured square at a different position on a grey background."""
    generator = torch.Generator().manual_seed(seed)
    images = torch.full((count, size, size, 3), 90, dtype=torch.uint8)
    for i in range(count):
        y, x = torch.randint(0, size - side, (2,), generator=generator).tolist()
        images[i, y : y + side, x : x + side] = torch.randint(0, 256, (3,), generator=generator).to(torch.uint8)
    return images


@pytest.mark.parametrize("quantizer", ["vq", "fsq"])
def test_latent_shapes_and_dtypes(quantizer):
    torch.manual_seed(0)
    config = VQConfig(**TINY, quantizer=quantizer, fsq_levels=(5, 5, 5))
    model = VQAutoencoder(config).eval()
    expected_dim = 8 * 8 * (4 if quantizer == "vq" else 3)
    assert model.latent_dim == config.latent_dim == expected_dim
    latent = model.encode(torch.randint(0, 256, (3, 40, 50, 3), dtype=torch.uint8))
    assert latent.shape == (3, expected_dim) and latent.dtype == torch.float32
    assert model.encode(torch.rand(2, 3, 32, 32)).shape == (2, expected_dim)
    out = model(torch.rand(2, 3, 32, 32))
    assert out["reconstruction"].shape == (2, 3, 32, 32) and out["indices"].shape == (2, 8, 8)
    assert 0 <= int(out["indices"].min()) and int(out["indices"].max()) < config.num_codes
    if quantizer == "fsq":  # FSQ latents sit on the grid of levels, rescaled to [-1, 1]
        assert latent.abs().max() <= 1 and torch.allclose(latent * 2, (latent * 2).round())


@pytest.mark.parametrize("quantizer", ["vq", "fsq"])
def test_straight_through_gradient_reaches_encoder(quantizer):
    torch.manual_seed(0)
    model = VQAutoencoder(VQConfig(**TINY, quantizer=quantizer)).eval()
    model(torch.rand(4, 3, 32, 32))["loss_reconstruction"].backward()
    first_conv = model.encoder[0]
    assert first_conv.weight.grad is not None and first_conv.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("quantizer", ["vq", "fsq"])
def test_training_reconstructs_much_better_than_at_initialisation(quantizer):
    images = squares()
    config = VQConfig(**TINY, quantizer=quantizer, fsq_levels=(5, 5, 5))
    torch.manual_seed(0)
    before = VQAutoencoder(config).eval()(images)["loss_reconstruction"].item()
    model, history = train_vq(images, config, steps=300, batch_size=16, lr=3e-3, seed=0, log_every=100, progress=False)
    after = model(images)["loss_reconstruction"].item()
    assert after < 0.2 * before, (before, after)
    assert [row["step"] for row in history.rows] == [100, 200, 300]
    assert not model.training


def phase_demos(demos: int = 4, length: int = 8, size: int = 32, seed: int = 0) -> torch.Tensor:
    """uint8 [demos * length, size, size, 3]: a large square at a random place and colour on every frame (what
    varies between demos), and a 4 px marker whose column gives the frame's phase in its demo (what a stage is)."""
    images = squares(demos * length, size=size, side=12, seed=seed)
    for i in range(demos * length):
        column = 2 + 3 * (i % length)
        images[i, size - 5 : size - 1, column : column + 4] = 255
    return images


def time_retrieval(model: VQAutoencoder, images: torch.Tensor, demos: int, length: int) -> float:
    """Share of (frame, other demo) pairs whose most similar frame of the other demo (cosine of the latents) is at
    its own time."""
    with torch.no_grad():
        unit = torch.nn.functional.normalize(model.encode(images), dim=1).view(demos, length, -1)
    hits = [
        (torch.einsum("td,sd->ts", unit[a], unit[b]).argmax(1) == torch.arange(length)).float().mean()
        for a in range(demos)
        for b in range(demos)
        if a != b
    ]
    return float(torch.stack(hits).mean())


def test_time_contrastive_term_aligns_frames_of_one_phase_across_demos():
    demos, length = 4, 8
    images = phase_demos(demos, length)
    config = VQConfig(**TINY)
    settings = dict(steps=200, batch_size=16, lr=3e-3, seed=0, log_every=100, progress=False)
    plain, _ = train_vq(images, config, **settings)
    aligned, history = train_vq(
        images, config, **settings, episode_lengths=[[length] * demos], time_contrastive_weight=1.0
    )
    assert "loss_time_contrastive" in history.final
    assert history.rows[-1]["loss_time_contrastive"] < history.rows[0]["loss_time_contrastive"]
    before, after = time_retrieval(plain, images, demos, length), time_retrieval(aligned, images, demos, length)
    assert after >= 0.95 and after > before + 0.2, (before, after)  # 1.00 against 0.70 here


def test_without_the_term_training_ignores_episode_lengths():
    images = phase_demos()
    settings = dict(steps=5, batch_size=4, seed=0, log_every=5, progress=False)
    one, _ = train_vq(images, VQConfig(**TINY), **settings)
    other, history = train_vq(images, VQConfig(**TINY), **settings, episode_lengths=[[8] * 4])
    assert "loss_time_contrastive" not in history.final
    for name, value in one.state_dict().items():
        assert torch.equal(value, other.state_dict()[name]), name


def test_demo_times_pairs_each_frame_with_another_demo_of_its_set_at_its_time():
    lengths = [[5, 9, 3], [7, 4]]
    times = DemoTimes(lengths)
    indices = torch.arange(times.frames)
    positives = times.positives(indices, torch.Generator().manual_seed(0))
    assert torch.equal(times.set[positives], times.set[indices])
    assert (times.episode[positives] != times.episode[indices]).all()
    gap = (times.tau[positives] - times.tau[indices]).abs()
    assert (gap <= 0.5 / (times.length[times.episode[positives]] - 1) + 1e-6).all()  # the nearest frame there


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(time_contrastive_weight=1.0), "needs the demos' episode_lengths"),
        (dict(time_contrastive_weight=1.0, episode_lengths=[[8, 8]]), "cover 16 frames, the frames are 32"),
        (dict(time_contrastive_weight=1.0, episode_lengths=[[32]]), ">= 2 non-empty demos per set"),
        (dict(time_contrastive_weight=-1.0), "time_contrastive_weight must be finite and >= 0"),
        (dict(temperature=0.0), "temperature must be finite and > 0"),
    ],
)
def test_bad_time_contrastive_settings_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        train_vq(phase_demos(), VQConfig(**TINY), steps=1, progress=False, **kwargs)


def test_dead_code_restart_revives_unused_codes():
    torch.manual_seed(0)
    data = torch.randn(512, 4)
    quantizer = EMAVectorQuantizer(16, 4, restart_window=2, dead_code_threshold=1.0)
    with torch.no_grad():  # a collapsed codebook: every code the same, so only code 0 is ever chosen
        quantizer.codebook.copy_(torch.nn.functional.normalize(torch.ones(16, 4), dim=1))
        quantizer.ema_sum.copy_(quantizer.codebook)
        quantizer.initialised.fill_(True)
    quantizer.eval()
    assert usage_from_indices(quantizer(data)[1], 16)["usage"] == 1 / 16
    quantizer.train()
    restarted = 0
    for _ in range(4):
        quantizer(data)
        restarted += quantizer.last_restarted
    quantizer.eval()
    assert restarted >= 14  # all but the one or two codes the collapsed codebook still used
    assert usage_from_indices(quantizer(data)[1], 16)["usage"] > 0.75
    # eval-mode forward passes change nothing
    codebook = quantizer.codebook.clone()
    quantizer(data)
    assert torch.equal(codebook, quantizer.codebook)


def test_codebook_usage_report():
    torch.manual_seed(0)
    model = VQAutoencoder(VQConfig(**TINY))
    usage = model.codebook_usage(squares(4))
    assert 0 < usage["usage"] <= 1 and 1 <= usage["perplexity"] <= 32
    assert model.training  # the report restores the mode it found
    assert usage_from_indices(torch.arange(8), 8) == {"usage": 1.0, "perplexity": 8.0}


@pytest.mark.parametrize("quantizer", ["vq", "fsq"])
def test_checkpoint_round_trip_gives_identical_latents(tmp_path, quantizer):
    images = squares(8)
    model, _ = train_vq(images, VQConfig(**TINY, quantizer=quantizer), steps=5, batch_size=8, progress=False)
    path = save_checkpoint(model, tmp_path / "encoder.pt", extra={"task": "squares"})
    loaded, extra = load_checkpoint(path, return_extra=True)
    assert extra == {"task": "squares"} and loaded.config == model.config
    assert torch.equal(loaded.encode(images), model.encode(images))
    torch.save({"something": "else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")
    # what a checkpoint holds (content fingerprints hash all of it): the marker, the config, the weights, the extra
    blob = torch.load(path, weights_only=True)
    assert set(blob) == {"format", "config", "state_dict", "extra"} and blob["format"] == "kf_torchrl.vq_autoencoder"


def test_inference_sees_the_pixels_training_was_given():
    # train_vq learns from prepare_frames' stored uint8 frames; encoding raw frames must resize them identically.
    model = VQAutoencoder(VQConfig(**TINY))
    raw = [
        torch.randint(0, 256, (4, 96, 96, 3), dtype=torch.uint8),
        torch.randint(0, 256, (3, 48, 48, 3), dtype=torch.uint8),
    ]
    stored = prepare_frames(model, raw)
    assert stored.dtype == torch.uint8 and stored.shape == (7, 3, 32, 32)
    assert torch.equal(torch.cat([model.preprocess(x) for x in raw]), stored.float() / 255)


def test_latent_encoder_writes_both_views_for_any_batch_shape():
    torch.manual_seed(0)
    model = VQAutoencoder(VQConfig(**TINY))
    encoder = LatentEncoder(model)
    encoder.train()  # frozen means frozen, whatever mode it is put in
    dim = model.latent_dim
    for batch in ([5], [2, 3]):
        td = TensorDict(
            {
                "image": torch.randint(0, 256, (*batch, 48, 48, 3), dtype=torch.uint8),
                "wrist_image": torch.randint(0, 256, (*batch, 24, 24, 3), dtype=torch.uint8),
            },
            batch_size=batch,
        )
        out = encoder(td)
        assert out["image_latent"].shape == (*batch, dim) and out["wrist_image_latent"].shape == (*batch, dim)
        assert not out["image_latent"].requires_grad and out["image_latent"].dtype == torch.float32
    flat = td["image"].reshape(-1, 48, 48, 3)
    assert torch.equal(out["image_latent"].reshape(-1, dim), model.eval().encode(flat))
    assert not any(p.requires_grad for p in encoder.parameters())
    codebook = encoder.autoencoder.quantizer.codebook.clone()
    encoder(td)
    assert torch.equal(codebook, encoder.autoencoder.quantizer.codebook)
    custom = make_latent_encoder(model, in_keys=[("observation", "image")], out_keys=[("observation", "z")])
    assert custom.out_keys == [("observation", "z")]
    with pytest.raises(ValueError, match="one out_key per in_key"):
        LatentEncoder(model, in_keys=["image"], out_keys=["a", "b"])


@pytest.mark.parametrize("quantizer", ["vq", "fsq"])
def test_onnx_runtime_gives_torchs_latents_and_survives_copies(quantizer):
    images = squares(16, size=48)
    model, _ = train_vq(images, VQConfig(**TINY, quantizer=quantizer), steps=20, batch_size=8, progress=False)
    reference, fast = LatentEncoder(model), LatentEncoder(model, runtime="onnxruntime")
    grid = lambda encoder, x: encoder.module.grid(encoder.autoencoder.preprocess(x) * 2 - 1)  # noqa: E731
    for batch in (1, 16):  # batch 1 too: the exported model's batch dimension is dynamic
        # the same codes: another code would move a cell by far more than rounding
        torch.testing.assert_close(grid(fast, images[:batch]), grid(reference, images[:batch]), rtol=0, atol=1e-6)
    views = images[:12].reshape(2, 2, 3, 48, 48, 3)
    td = TensorDict({"image": views[0], "wrist_image": views[1]}, batch_size=[2, 3])
    expected = reference(td.clone())
    for encoder in (fast, copy.deepcopy(fast), pickle.loads(pickle.dumps(fast))):  # Ray and ParallelEnv pickle
        out = encoder(td.clone())
        for key in ("image_latent", "wrist_image_latent"):
            torch.testing.assert_close(out[key], expected[key], rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="runtime must be one of"):
        LatentEncoder(model, runtime="tensorrt")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(quantizer="pq"), "quantizer must be one of"),
        (dict(image_size=50), "divisible"),
        (dict(hidden_channels=()), "hidden_channels"),
        (dict(codebook_size=1), "codebook_size"),
        (dict(fsq_levels=(8, 1)), "fsq_levels"),
        (dict(commitment_weight=-1.0), "commitment_weight"),
        (dict(codebook_decay=1.0), "codebook_decay"),
        (dict(restart_window=-1), "restart_window"),
        (dict(dead_code_threshold=0.0), "dead_code_threshold"),
        (dict(latent_channels=0), "latent_channels"),
        (dict(latent_channels=2.5), "latent_channels must be a positive int"),
    ],
)
def test_bad_config_values_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VQConfig(**{**TINY, **kwargs})


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(steps=0), "steps must be a positive int, got 0"),
        (dict(batch_size=2.0), "batch_size must be a positive int"),
        (dict(log_every=-1), "log_every must be a positive int"),
        (dict(lr=float("nan")), "lr must be finite"),
    ],
)
def test_bad_training_settings_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        train_vq(squares(2), VQConfig(**TINY), progress=False, **kwargs)


def test_wrong_images_raise_clear_errors():
    model = VQAutoencoder(VQConfig(**TINY))
    with pytest.raises(ValueError, match="channels last"):
        model.encode(torch.zeros(2, 3, 32, 32, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"\[B, 3, 32, 32\]"):
        model.encode(torch.zeros(2, 3, 64, 64))
    with pytest.raises(ValueError, match="channels last"):
        model.encode(torch.zeros(32, 32, 3, dtype=torch.uint8))
    with pytest.raises(TypeError, match="dtype"):
        model.encode(torch.zeros(2, 32, 32, 3, dtype=torch.int32))
    with pytest.raises(ValueError, match="uint8"):
        train_vq(torch.zeros(4, 32, 32, 3), VQConfig(**TINY), steps=1, progress=False)
