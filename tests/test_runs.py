"""Run provenance: fingerprints by content, settings checks, and SIGTERM as a way out that saves."""

import os
import signal
import threading

import pytest
import torch

from kf_torchrl.encoders import VQAutoencoder, VQConfig, save_checkpoint
from kf_torchrl.runs import check_resumable, content_fingerprint, fingerprints, settings_differences, sigterm_raises


def test_a_checkpoint_is_fingerprinted_by_its_content_not_its_place(tmp_path):
    model = VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8,)))
    here = save_checkpoint(model, tmp_path / "a" / "encoder.pt", extra={"demos_path": "outputs/demos"})
    there = save_checkpoint(model, tmp_path / "b" / "other.pt", extra={"demos_path": "/elsewhere/demos"})
    assert here.read_bytes() != there.read_bytes() and content_fingerprint(here) == content_fingerprint(there)
    other_metadata = save_checkpoint(model, tmp_path / "c.pt", extra={"demos_path": "outputs/demos", "seed": 1})
    assert content_fingerprint(other_metadata) != content_fingerprint(here)
    with torch.no_grad():
        next(model.parameters()).add_(1e-3)
    assert content_fingerprint(save_checkpoint(model, tmp_path / "d.pt")) != content_fingerprint(
        save_checkpoint(VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8,))), tmp_path / "e.pt")
    )
    manifest = tmp_path / "manifest.json"
    manifest.write_text('{"episodes": []}')
    assert fingerprints({"demos": manifest, "encoder": tmp_path / "none.pt"})["encoder"] is None


def test_settings_differences_and_resume_checks_name_every_difference():
    saved = {"seed": 0, "frames": 100, "intervention": {"tool_patience": 3}, "gone": 1}
    current = {"seed": 0, "frames": 200, "intervention": {"tool_patience": 2}, "new": 2}
    assert settings_differences(saved, current, allowed=("frames",)) == {
        "gone": (1, None),
        "intervention": ({"tool_patience": 3}, {"tool_patience": 2}),
        "new": (None, 2),
    }
    with pytest.raises(ValueError, match=r"gone: 1 there, None now, intervention: .*new: None there, 2 now"):
        check_resumable(saved, current, ("frames",), "out")
    check_resumable(saved, current, ("frames", "intervention", "gone", "new"), "out")


def test_sigterm_raises_in_the_main_thread_and_restores_the_handler():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as stop, sigterm_raises():
        os.kill(os.getpid(), signal.SIGTERM)
    assert stop.value.code == 128 + signal.SIGTERM and signal.getsignal(signal.SIGTERM) is before
    entered = []

    def elsewhere():  # no signal handlers outside the main thread: nothing to change
        with sigterm_raises():
            entered.append(signal.getsignal(signal.SIGTERM))

    thread = threading.Thread(target=elsewhere)
    thread.start()
    thread.join()
    assert entered == [before]


def test_a_generator_fingerprints_alike_with_or_without_its_format_marker(tmp_path):
    """Generator checkpoints saved before the format marker existed fingerprint as the same weights saved now."""
    from kf_torchrl.modules import GeneratorConfig, KeyframeGenerator, TaskEmbedding, save_generator

    torch.manual_seed(0)
    generator = KeyframeGenerator(
        GeneratorConfig(horizon=2, latent_dims=(4, 4), width=8, layers=1), TaskEmbedding(["open the dish"])
    )
    marked = save_generator(generator, tmp_path / "generator.pt", extra={"instruction": "open the dish"})
    blob = torch.load(marked, weights_only=True)
    assert blob.pop("format") == "kf_torchrl.keyframe_generator"
    torch.save(blob, tmp_path / "unmarked.pt")
    assert content_fingerprint(tmp_path / "unmarked.pt") == content_fingerprint(marked)
