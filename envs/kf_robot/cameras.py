"""Cameras read on the client's machine: ``OpenCVCamera`` (a USB camera or a stream, through OpenCV).

A ``RobotEnv`` takes any object with ``size`` ((height, width)), ``read() -> (image, age_s)`` and ``close()`` for an
observation key; the image must be RGB ``uint8`` of shape ``(height, width, 3)`` and ``age_s`` the seconds since it
was captured, which the env's watchdog checks.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from kf_lab.cameras import check_image_size

import cv2
import numpy as np

from .protocol import RobotTimeoutError


def open_capture(source: int | str):
    """Opens ``cv2.VideoCapture(source)`` with a one-frame driver buffer, where the backend supports it, so that
    a slow reader does not get frames that queued up in the driver."""
    capture = cv2.VideoCapture(source)
    capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    return capture


def to_observation(frame: np.ndarray, size: tuple[int, int], center_crop: bool = True) -> np.ndarray:
    """A BGR (or grey) OpenCV frame as an RGB ``uint8`` observation of ``size`` (height, width).

    With ``center_crop`` the frame is first cropped about its centre to the aspect ratio of ``size``, so objects
    keep their proportions (a simulated square camera and a 4:3 webcam then see the same shapes).

    Examples:
        >>> import numpy as np
        >>> frame = np.zeros((480, 640, 3), np.uint8); frame[..., 0] = 200  # pure blue in OpenCV's BGR order
        >>> image = to_observation(frame, (64, 64))
        >>> image.shape, image[0, 0].tolist()
        ((64, 64, 3), [0, 0, 200])
    """
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or not (frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 3)):
        raise ValueError(f"expected a BGR or grey uint8 frame, got {frame.dtype} of shape {frame.shape}")
    height, width = size
    if center_crop:
        rows, cols = frame.shape[:2]
        if cols * height > rows * width:  # too wide: keep the middle columns
            keep = max(round(rows * width / height), 1)
            frame = frame[:, (cols - keep) // 2 : (cols - keep) // 2 + keep]
        else:  # too tall (or exact): keep the middle rows
            keep = max(round(cols * height / width), 1)
            frame = frame[(rows - keep) // 2 : (rows - keep) // 2 + keep]
    # INTER_AREA averages the pixels a downscale drops, instead of aliasing them away
    frame = cv2.resize(frame, (width, height), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(frame, cv2.COLOR_GRAY2RGB if frame.ndim == 2 else cv2.COLOR_BGR2RGB)


class OpenCVCamera:
    """A camera read through OpenCV on a background thread, so ``read`` returns the newest frame and its age.

    A blocking ``VideoCapture.read`` in the control loop would hand out frames that waited in the driver's queue,
    and nothing would say how old they are. Here a thread grabs continuously; ``read`` returns the newest frame,
    resized (and centre-cropped) to ``size`` and converted to RGB, with the seconds since it was grabbed. A camera
    that stops delivering keeps its last frame, whose age then grows until the env's watchdog stops the robot.

    Args:
        source: a device index (``0``) or a stream URL / file path, as ``cv2.VideoCapture`` takes.
        size: observation size, an int or (height, width).
        center_crop: crop to the aspect ratio of ``size`` before resizing.
        first_frame_timeout: seconds ``read`` waits for the first frame.
        capture_factory: makes the capture object from ``source`` (default ``open_capture``); any object with
            ``isOpened()``, ``read() -> (ok, frame)`` and ``release()`` will do.
        clock: monotonic time in seconds, for the frame ages.

    Raises:
        OSError: if the capture cannot be opened.

    Examples:
        >>> import numpy as np, time
        >>> class StillCapture:  # a stand-in for cv2.VideoCapture: the same grey frame, 100 times a second
        ...     def isOpened(self): return True
        ...     def read(self): time.sleep(0.01); return True, np.full((120, 160), 90, np.uint8)
        ...     def release(self): pass
        >>> camera = OpenCVCamera(0, size=(48, 64), capture_factory=lambda source: StillCapture())
        >>> image, age = camera.read()
        >>> image.shape, image.dtype, int(image[0, 0, 0]), age < 1.0
        ((48, 64, 3), dtype('uint8'), 90, True)
        >>> camera.close()
    """

    def __init__(
        self,
        source: int | str,
        size,
        center_crop: bool = True,
        first_frame_timeout: float = 5.0,
        capture_factory: Callable = open_capture,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.source, self.size = source, check_image_size("size", size)
        self.center_crop, self.first_frame_timeout, self._clock = center_crop, first_frame_timeout, clock
        self._capture = capture_factory(source)
        if not self._capture.isOpened():
            raise OSError(f"cannot open camera {source!r} (is it connected, and may this user read it?)")
        self._latest: tuple[np.ndarray, float] | None = None
        self._error: Exception | None = None
        self._first_frame = threading.Event()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._grab, name=f"kf_robot-camera-{source}", daemon=True)
        self._thread.start()

    def _grab(self) -> None:
        while not self._closed.is_set():
            ok, frame = self._capture.read()
            if not ok or frame is None:
                self._closed.wait(0.01)  # a camera that fails fast must not spin a core
                continue
            stamp = self._clock()
            try:
                # one tuple assignment: read() never sees a frame with another frame's time stamp
                self._latest = (to_observation(frame, self.size, self.center_crop), stamp)
            except ValueError as error:
                self._error = error
                self._closed.set()
            self._first_frame.set()

    def read(self) -> tuple[np.ndarray, float]:
        """The newest frame (RGB ``uint8``, ``size``) and its age in seconds.

        Raises:
            RobotTimeoutError: if no frame arrived within ``first_frame_timeout`` of the first read.
            ValueError: if the camera gives frames that are not BGR or grey ``uint8``.
        """
        if not self._first_frame.wait(self.first_frame_timeout):
            raise RobotTimeoutError(f"camera {self.source!r} gave no frame within {self.first_frame_timeout} s")
        if self._error is not None:
            raise ValueError(f"camera {self.source!r}: {self._error}")
        image, stamp = self._latest
        return image, self._clock() - stamp

    def close(self) -> None:
        """Stops the grabbing thread and releases the capture."""
        self._closed.set()
        self._thread.join(timeout=1.0)
        self._capture.release()
