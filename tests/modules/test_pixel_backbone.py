"""The trainable pixel encoder keeps where things are, and its backbone feeds the actor like any other."""

import pytest
import torch
from tensordict import TensorDict

from kf_torchrl.modules import ConsistencyActor, ImageBackbone, LatentBackbone, PixelEncoder
from kf_torchrl.objectives import ConRFTLoss


def test_the_encoder_tells_where_a_bright_square_is():
    """No global pooling: a read-out fitted on a few positions tells them apart (a pooled map could not)."""
    torch.manual_seed(0)
    images = torch.zeros(8, 32, 32, 3, dtype=torch.uint8)
    positions = torch.tensor([[2, 2], [2, 20], [20, 2], [20, 20], [10, 10], [2, 10], [10, 2], [20, 10]])
    for image, (row, column) in zip(images, positions):
        image[row : row + 8, column : column + 8] = 255
    target = positions.float() / 32
    encoder = PixelEncoder(side=32, out_dim=2)
    optimiser = torch.optim.Adam(encoder.parameters(), lr=3e-3)
    for _ in range(300):
        loss = (encoder(images) - target).pow(2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert (encoder(images) - target).abs().max() < 0.05


def test_images_are_resized_to_the_encoders_side():
    encoder = PixelEncoder(side=16, out_dim=3)
    small, large = torch.zeros(2, 16, 16, 3, dtype=torch.uint8), torch.zeros(2, 64, 64, 3, dtype=torch.uint8)
    assert torch.allclose(encoder(small), encoder(large))  # a blank image is blank at any size


@pytest.mark.parametrize("side", [8, 40])
def test_rejects_a_side_that_is_not_a_multiple_of_16(side):
    with pytest.raises(ValueError, match="multiple of 16"):
        PixelEncoder(side=side, out_dim=2)


def test_bc_trains_the_pixel_encoder_with_the_actor():
    torch.manual_seed(0)
    backbone = ImageBackbone(LatentBackbone(("z",), (4,), None, projection_dim=4), side=16, projection_dim=4)
    actor = ConsistencyActor(backbone, 2, hidden=(16,))
    loss = ConRFTLoss(actor, None, q_weight=0.0)
    batch = TensorDict(
        {
            "z": torch.randn(6, 4),
            "wrist_image": torch.randint(0, 256, (6, 16, 16, 3), dtype=torch.uint8),
            "action": torch.rand(6, 2) * 2 - 1,
        },
        [6],
    )
    before = [p.clone() for p in backbone.pixels.parameters()]
    total, _ = loss.actor_loss(batch)
    total.backward()
    torch.optim.SGD(loss.parameters(), lr=0.1).step()
    assert any(not torch.equal(a, b) for a, b in zip(before, backbone.pixels.parameters()))
    assert actor(batch.exclude("action"))["action"].shape == (6, 2)
