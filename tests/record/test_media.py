import imageio.v3 as iio
import numpy as np
import pytest

from kf_torchrl.record import picture_strip, save_picture_strip, save_video


def frames(count, front=(40, 40), wrist=(20, 16)):
    return [(np.full((*front, 3), i, np.uint8), np.full((*wrist, 3), 100 + i, np.uint8)) for i in range(count)]


def test_picture_strip_layout_keeps_first_and_last():
    strip = picture_strip(frames(10), count=3)
    assert strip.shape == (60, 120, 3)
    assert strip[0, 0, 0] == 0 and strip[0, -1, 0] == 9  # first and last front frames
    assert strip[45, 0, 0] == 100 and strip[45, 39, 0] == 255  # wrist view below, padded with white


def test_save_files_roundtrip(tmp_path):
    png = save_picture_strip(frames(4), tmp_path / "a" / "strip.png", count=4)
    assert iio.imread(png).shape == (60, 160, 3)
    gif = save_video(frames(5), tmp_path / "video.gif")
    assert iio.imread(gif, index=None).shape[0] == 5


def test_bad_inputs():
    with pytest.raises(ValueError, match="at least one"):
        picture_strip([])
    with pytest.raises(ValueError, match="wider"):
        picture_strip(frames(2, front=(10, 10), wrist=(10, 20)))
