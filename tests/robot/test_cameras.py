"""OpenCVCamera with stand-in capture objects (there is no camera here): conversion, cropping, frame ages, faults."""

import threading
import time

from kf_robot import OpenCVCamera, RobotTimeoutError
from kf_robot.cameras import to_observation

import numpy as np
import pytest


class FakeCapture:
    """Stands in for cv2.VideoCapture: hands out the given frames, then reports failed reads (a camera unplugged)."""

    def __init__(self, frames, opened=True):
        self.frames, self.opened = list(frames), opened
        self.exhausted, self.released = threading.Event(), False

    def isOpened(self):
        return self.opened

    def read(self):
        time.sleep(0.002)  # a real capture blocks until the next frame
        if not self.frames:
            self.exhausted.set()
            return False, None
        return True, self.frames.pop(0)

    def release(self):
        self.released = True


class ManualClock:
    def __init__(self):
        self.now = 50.0

    def __call__(self):
        return self.now


def bgr(height, width, blue, green, red):
    frame = np.empty((height, width, 3), np.uint8)
    frame[...] = (blue, green, red)
    return frame


@pytest.fixture
def open_camera():
    """Makes OpenCVCameras over FakeCaptures; closed after the test."""
    made = []

    def make(frames, size=(48, 64), **kwargs):
        capture = FakeCapture(frames)
        made.append(OpenCVCamera(3, size, capture_factory=lambda source: capture, **kwargs))
        return made[-1], capture

    yield make
    for camera in made:
        camera.close()


def test_frames_are_resized_to_the_observation_and_converted_to_rgb(open_camera):
    camera, capture = open_camera([bgr(480, 640, 10, 20, 30)], size=(48, 64))
    image, age = camera.read()
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8
    assert np.all(image == [30, 20, 10]), "BGR became RGB"
    assert camera.size == (48, 64) and 0 <= age < 1


def test_the_centre_crop_keeps_the_middle_at_the_observation_aspect_ratio():
    frame = bgr(100, 200, 255, 0, 0)  # blue sides...
    frame[:, 50:150] = (0, 255, 0)  # ...a green middle square
    np.testing.assert_array_equal(to_observation(frame, (20, 20)), np.full((20, 20, 3), (0, 255, 0), np.uint8))
    squashed = to_observation(frame, (20, 20), center_crop=False)
    assert np.all(squashed[:, 0] == (0, 0, 255)), "without the crop, the blue sides stay (squashed)"
    tall = bgr(200, 100, 0, 0, 0)
    tall[50:150] = (255, 255, 255)
    assert np.all(to_observation(tall, (10, 10)) == 255), "a tall frame keeps its middle rows"


def test_grey_frames_become_rgb_and_other_formats_are_refused(open_camera):
    assert to_observation(np.full((30, 40), 77, np.uint8), (6, 8)).shape == (6, 8, 3)
    for bad in (np.zeros((30, 40, 3), np.float32), np.zeros((30, 40, 4), np.uint8)):
        with pytest.raises(ValueError, match="expected a BGR or grey uint8 frame"):
            to_observation(bad, (6, 8))
    camera, _ = open_camera([np.zeros((30, 40, 3), np.float32)])
    with pytest.raises(ValueError, match="camera 3: expected a BGR or grey uint8 frame"):
        camera.read()


def test_read_gives_the_newest_frame_and_its_age_grows_when_the_camera_stops(open_camera):
    clock = ManualClock()
    frames = [bgr(60, 80, 0, 0, value) for value in (10, 20, 30)]
    camera, capture = open_camera(frames, size=(6, 8), clock=clock)
    assert capture.exhausted.wait(2)
    image, age = camera.read()
    assert image[0, 0, 0] == 30 and age == 0.0, "the newest of the three frames, just grabbed"
    clock.now += 0.75
    image, age = camera.read()
    assert image[0, 0, 0] == 30 and age == pytest.approx(0.75), "no new frame: the old one ages"


def test_a_camera_that_cannot_be_opened_raises_at_once():
    with pytest.raises(OSError, match="cannot open camera '/dev/video9'"):
        OpenCVCamera("/dev/video9", 64, capture_factory=lambda source: FakeCapture([], opened=False))


def test_a_camera_that_never_delivers_times_out_on_the_first_read(open_camera):
    camera, _ = open_camera([], first_frame_timeout=0.05)
    with pytest.raises(RobotTimeoutError, match="camera 3 gave no frame within 0.05 s"):
        camera.read()


def test_close_stops_the_thread_and_releases_the_capture(open_camera):
    camera, capture = open_camera([bgr(10, 10, 0, 0, 0)] * 3)
    camera.read()
    camera.close()
    assert capture.released and not camera._thread.is_alive()


def test_bad_sizes_are_refused():
    with pytest.raises(ValueError, match="size must be an int or a"):
        OpenCVCamera(0, "large", capture_factory=lambda source: FakeCapture([]))
