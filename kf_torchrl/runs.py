"""Run provenance: what a training run read (content fingerprints) and the machine it ran on, whether a saved run
may be resumed with given settings, and a SIGTERM that stops a run the way Ctrl-C does, so that it saves on the way
out."""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import os
import platform
import signal
import subprocess
import threading
from collections.abc import Iterable
from pathlib import Path

import torch

from kf_torchrl.checkpoints import fingerprint_content

# Where a checkpoint's own inputs lay, as its recipe was given them (absolute or relative paths): a place, not
# content, so not fingerprinted (those inputs are fingerprinted themselves).
RECORDED_PLACES = ("demos_path", "demos", "encoder")


def _hash_value(digest, value) -> None:
    """Feeds ``value`` (a checkpoint's tensors, containers and scalars) to ``digest`` in a fixed order."""
    if isinstance(value, torch.Tensor):
        flat = value.detach().cpu().contiguous().reshape(-1)
        digest.update(f"tensor {value.dtype} {tuple(value.shape)};".encode())
        digest.update(flat.view(torch.uint8).numpy().tobytes())
    elif isinstance(value, dict):
        digest.update(f"dict {len(value)};".encode())
        for key in sorted(value, key=str):
            _hash_value(digest, key)
            _hash_value(digest, value[key])
    elif isinstance(value, (list, tuple)):
        digest.update(f"{type(value).__name__} {len(value)};".encode())
        for item in value:
            _hash_value(digest, item)
    else:  # str, int, float, bool, None
        digest.update(f"{type(value).__name__} {value!r};".encode())


def content_fingerprint(path: str | Path) -> str:
    """SHA-256 of what an input holds: a JSON file's bytes (a demo set's manifest holds every array's CRC); for a
    ``.pt`` checkpoint, its tensors, config and metadata less ``RECORDED_PLACES``, so the same weights trained in
    another folder (or saved under another file name, or by another torch version) give the same fingerprint, and
    less a format marker that older files of the format lack (``kf_torchrl.checkpoints.fingerprint_content``).

    Examples:
        >>> import tempfile
        >>> from kf_torchrl.encoders import VQAutoencoder, VQConfig, save_checkpoint
        >>> model, folder = VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8,))), Path(tempfile.mkdtemp())
        >>> here = save_checkpoint(model, folder / "a.pt", extra={"demos_path": "outputs/demos"})
        >>> there = save_checkpoint(model, folder / "b.pt", extra={"demos_path": "/elsewhere/demos"})
        >>> content_fingerprint(here) == content_fingerprint(there)
        True
    """
    path = Path(path)
    if path.suffix != ".pt":
        return hashlib.sha256(path.read_bytes()).hexdigest()
    blob = fingerprint_content(torch.load(path, map_location="cpu", weights_only=True))
    if isinstance(blob.get("extra"), dict):
        blob["extra"] = {key: value for key, value in blob["extra"].items() if key not in RECORDED_PLACES}
    digest = hashlib.sha256()
    _hash_value(digest, blob)
    return digest.hexdigest()


def fingerprints(files: dict[str, Path]) -> dict[str, str | None]:
    """``content_fingerprint`` of each named file (None where missing), sorted by name.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> _ = (folder / "manifest.json").write_text("{}")
        >>> {name: value and value[:8] for name, value in fingerprints(
        ...     {"demos": folder / "manifest.json", "encoder": folder / "missing.pt"}).items()}
        {'demos': '44136fa3', 'encoder': None}
    """
    return {name: content_fingerprint(path) if path.exists() else None for name, path in sorted(files.items())}


# What an artefact's numbers can depend on beyond the settings: the numeric libraries, and the software renderer
# (Debian's Mesa, outside the Python environment's pins).
MACHINE_LIBRARIES = ("torch", "numpy", "mujoco", "torchrl", "tensordict")
VECTOR_FLAG_PREFIXES = ("sse4", "avx", "fma", "f16c", "amx")


def machine_record() -> dict:
    """The machine a run or an artefact is made on: the CPU's model and vector instruction sets (torch's, oneDNN's
    and NumPy's kernels dispatch on them), the cores, the numeric libraries' versions and the renderer's (Mesa's)
    version where the system's package manager names it. Artefacts made again on another machine need not come out
    the same (docs/reproducibility.md); two records say what differed.

    Examples:
        >>> record = machine_record()
        >>> sorted(record)
        ['cores', 'cpu', 'cpu_vector_flags', 'libraries', 'mesa', 'python', 'torch_cpu_capability']
        >>> record["libraries"]["torch"] == importlib.metadata.version("torch")
        True
    """
    cpu, flags = platform.processor(), []
    with contextlib.suppress(OSError):  # Linux names the model and the flags; elsewhere the processor alone
        info = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())  # the first core's
        cpu = info.get("model name", cpu)
        flags = sorted(flag for flag in info.get("flags", "").split() if flag.startswith(VECTOR_FLAG_PREFIXES))
    mesa = None
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        listed = subprocess.run(
            ["dpkg-query", "-W", "-f=${Version}", "libegl-mesa0"], capture_output=True, text=True, timeout=10
        )
        mesa = listed.stdout.strip() or None
    return {
        "cpu": cpu,
        "cpu_vector_flags": flags,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "libraries": {name: importlib.metadata.version(name) for name in MACHINE_LIBRARIES},
        "mesa": mesa,
    }


def settings_differences(saved: dict, current: dict, allowed: Iterable[str] = ()) -> dict[str, tuple]:
    """The settings (top-level keys) on which ``saved`` and ``current`` differ, less ``allowed``:
    key -> (saved value, current value); a key missing on one side counts as None there.

    Examples:
        >>> settings_differences({"seed": 0, "frames": 100}, {"seed": 1, "frames": 200}, allowed=("frames",))
        {'seed': (0, 1)}
    """
    allowed = set(allowed)
    return {
        key: (saved.get(key), current.get(key))
        for key in sorted(saved.keys() | current.keys())
        if key not in allowed and saved.get(key) != current.get(key)
    }


def check_resumable(saved: dict, current: dict, allowed: Iterable[str], where: str | Path) -> None:
    """Raises ``ValueError`` naming every setting on which a saved run (at ``where``) and the current settings
    differ beyond ``allowed`` (what a resumed run may change: its budget, how it reports, how it computes).

    Examples:
        >>> check_resumable({"seed": 0, "frames": 100}, {"seed": 0, "frames": 200}, ("frames",), "outputs/run")
        >>> check_resumable({"seed": 0}, {"seed": 1}, (), "outputs/run")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: outputs/run holds a run made with other settings (seed: 0 there, 1 now): resume it with its ...
    """
    different = settings_differences(saved, current, allowed)
    if different:
        raise ValueError(
            f"{where} holds a run made with other settings ("
            + ", ".join(f"{key}: {there!r} there, {now!r} now" for key, (there, now) in different.items())
            + "): resume it with its own settings or pick another --output-dir"
        )


@contextlib.contextmanager
def sigterm_raises():
    """Within it, SIGTERM (how ``kill``, a scheduler or a closing session stops a process) raises ``SystemExit`` in
    the main thread, as Ctrl-C raises ``KeyboardInterrupt``, so that a stopped run saves its checkpoint on the way
    out; a second SIGTERM is ignored so that it cannot cut the saving short. Outside the main thread, where Python
    sets no signal handlers, it changes nothing.

    Examples:
        >>> import os
        >>> try:
        ...     with sigterm_raises():
        ...         os.kill(os.getpid(), signal.SIGTERM)
        ... except SystemExit as stop:
        ...     print(stop.code)
        143
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
