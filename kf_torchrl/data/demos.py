"""Demonstrations on disk: one memory-mapped TensorDict per episode, with a manifest that makes damage detectable.

The format depends on nothing simulated, so demos recorded on hardware or by teleoperation use it unchanged.

Layout of a demo set directory::

    manifest.json           format version, free-form metadata (task, instruction, camera sizes, stage names...),
                            and per episode: its length and, per key, shape, dtype, byte size and CRC-32
    episodes/000000/...     the episode as ``TensorDict.memmap`` writes it

An episode is a TensorDict of ``T + 1`` rows for ``T`` actions, in the RLDS style: row ``t`` holds the
observation at time ``t`` (any keys: ``image``, ``wrist_image``, ``proprio``...), the ``action`` taken there and
the ``reward`` received for it; the last row holds the final observation, a zero action and zero reward.
``is_first``, ``is_last`` and ``is_terminal`` (the episode ended by termination, not truncation) mark the
boundaries, and ``stage`` the ground-truth stage index (``-1`` where unknown, e.g. on hardware).

TensorDict's own ``load_memmap`` silently accepts a truncated file and silently drops a missing one, which is why
the manifest records sizes and checksums and ``load_demos`` checks them.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
import zlib
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from kf_torchrl.runs import settings_differences

FORMAT = "kf_torchrl.demos"
VERSION = 1
REQUIRED_KEYS = ("action", "reward", "is_first", "is_last", "is_terminal")


class DemoFormatError(ValueError):
    """A demo set that is missing, corrupt, truncated or does not meet a requirement; says which file and episode.

    Examples:
        >>> import numpy as np, os, tempfile
        >>> obs = [{"proprio": np.zeros(7, np.float32)} for _ in range(4)]
        >>> path = os.path.join(tempfile.mkdtemp(), "demos")
        >>> with DemoWriter(path) as writer:
        ...     writer.add_episode(make_episode(obs, np.ones((3, 7)), np.zeros(3), terminated=True))
        >>> with open(os.path.join(path, "episodes", "000000", "action.memmap"), "r+b") as file:
        ...     _ = file.truncate(8)  # a copy cut short
        >>> load_demos(path)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        kf_torchrl.data.demos.DemoFormatError: ...action.memmap: truncated... (episode 0 ..., key 'action')
        >>> issubclass(DemoFormatError, ValueError)
        True
    """


def make_episode(observations: list[dict], actions, rewards, terminated: bool, stages=None) -> TensorDict:
    """Builds an episode TensorDict from ``T + 1`` observations, ``T`` actions and ``T`` rewards.

    Args:
        observations: one dict of arrays per time step, the final observation included.
        actions: ``T`` actions.
        rewards: ``T`` rewards.
        terminated: whether the episode ended by termination (success or failure) rather than truncation.
        stages: optional ``T + 1`` ground-truth stage indices; ``-1`` everywhere when omitted.

    Examples:
        >>> import numpy as np
        >>> obs = [{"proprio": np.zeros(7, np.float32)} for _ in range(4)]
        >>> episode = make_episode(obs, np.ones((3, 7)), np.zeros(3), terminated=True)
        >>> episode.batch_size, episode["is_last"].tolist(), episode["action"][-1].abs().sum().item()
        (torch.Size([4]), [False, False, False, True], 0.0)
    """
    steps = len(observations)
    actions = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    rewards = torch.as_tensor(np.asarray(rewards), dtype=torch.float32).reshape(-1)
    if steps < 2 or actions.shape[0] != steps - 1 or rewards.shape[0] != steps - 1:
        raise ValueError(
            f"an episode needs T + 1 >= 2 observations for T actions and rewards; got {steps} "
            f"observations, {actions.shape[0]} actions, {rewards.shape[0]} rewards"
        )
    episode = TensorDict(
        {key: torch.as_tensor(np.stack([o[key] for o in observations])) for key in observations[0]}, batch_size=[steps]
    )
    episode["action"] = torch.cat([actions, torch.zeros_like(actions[:1])])
    episode["reward"] = torch.cat([rewards, torch.zeros(1)])
    flags = torch.zeros(steps, dtype=torch.bool)
    episode["is_first"] = flags.clone().index_fill_(0, torch.tensor([0]), True)
    episode["is_last"] = flags.clone().index_fill_(0, torch.tensor([steps - 1]), True)
    episode["is_terminal"] = episode["is_last"] & terminated
    stages = torch.full((steps,), -1) if stages is None else torch.as_tensor(np.asarray(stages)).long()
    if stages.shape != (steps,):
        raise ValueError(f"stages must have one entry per observation ({steps}), got shape {tuple(stages.shape)}")
    episode["stage"] = stages
    return episode


def _check_episode(episode: TensorDict) -> None:
    if episode.batch_dims != 1 or episode.batch_size[0] < 2:
        raise ValueError(
            f"an episode is a TensorDict with one batch dimension of T + 1 >= 2 rows, got "
            f"batch size {tuple(episode.batch_size)}"
        )
    missing = [key for key in REQUIRED_KEYS if key not in episode.keys()]
    if missing:
        raise ValueError(f"episode is missing the keys {missing}")
    first, last, terminal = episode["is_first"], episode["is_last"], episode["is_terminal"]
    if not (first[0] and first.sum() == 1 and last[-1] and last.sum() == 1):
        raise ValueError("is_first must be set on the first row only and is_last on the last row only")
    if (terminal & ~last).any():
        raise ValueError("is_terminal may only be set on the last row")


def _leaf_files(episode_dir: Path, keys) -> dict:
    return {
        key: episode_dir.joinpath(*((key,) if isinstance(key, str) else key)).with_suffix(".memmap") for key in keys
    }


def _crc32(path: Path) -> int:
    checksum = 0
    with open(path, "rb") as stream:
        while chunk := stream.read(1 << 22):
            checksum = zlib.crc32(chunk, checksum)
    return checksum


class DemoWriter:
    """Writes a demo set episode by episode, so a large set never has to fit in memory.

    Everything goes to a temporary sibling directory that replaces ``path`` only when the writer closes without
    error: a failed or interrupted run leaves what was stored at ``path`` untouched.

    Args:
        path: the demo set directory to create.
        metadata: JSON-serialisable description (task, instruction, camera sizes, stage names, seeds, ...).
        overwrite: replace an existing demo set at ``path`` (only once the new one is complete).

    Examples:
        >>> import numpy as np, tempfile
        >>> obs = [{"proprio": np.zeros(7, np.float32)} for _ in range(4)]
        >>> path = tempfile.mkdtemp() + "/demos"
        >>> with DemoWriter(path, metadata={"task": "toy"}) as writer:
        ...     writer.add_episode(make_episode(obs, np.ones((3, 7)), np.zeros(3), terminated=True))
        >>> demos = load_demos(path)
        >>> len(demos), demos.metadata["task"], demos[0]["action"].shape
        (1, 'toy', torch.Size([4, 7]))
    """

    def __init__(self, path: str | Path, metadata: dict | None = None, overwrite: bool = False):
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(
                f"{self.path} already exists; pass overwrite=True to replace it once the new demo set is complete"
            )
        self.metadata = dict(metadata or {})
        json.dumps(self.metadata)  # fail now, not after hours of recording, if it is not serialisable
        self._partial = self.path.with_name(f".{self.path.name}.partial-{uuid.uuid4().hex[:8]}")
        (self._partial / "episodes").mkdir(parents=True)
        self._episodes: list[dict] = []

    def add_episode(self, episode: TensorDict) -> None:
        """Validates and stores one episode (see the module docstring for its layout)."""
        _check_episode(episode)
        name = f"{len(self._episodes):06d}"
        episode_dir = self._partial / "episodes" / name
        episode.memmap(prefix=episode_dir)
        keys = {}
        for key, file in _leaf_files(episode_dir, episode.keys(include_nested=True, leaves_only=True)).items():
            value = episode.get(key)
            keys[json.dumps(key)] = {
                "shape": list(value.shape),
                "dtype": str(value.dtype),
                "bytes": file.stat().st_size,
                "crc32": _crc32(file),
            }
        self._episodes.append({"name": name, "length": int(episode.batch_size[0]), "keys": keys})

    def close(self) -> Path:
        if not self._episodes:
            self.abort()
            raise DemoFormatError(f"{self.path}: no episode was added; nothing written")
        manifest = {"format": FORMAT, "version": VERSION, "metadata": self.metadata, "episodes": self._episodes}
        (self._partial / "manifest.json").write_text(json.dumps(manifest, indent=1))
        old = None
        if self.path.exists():
            old = self.path.with_name(f".{self.path.name}.old-{uuid.uuid4().hex[:8]}")
            os.replace(self.path, old)
        os.replace(self._partial, self.path)
        if old is not None:
            shutil.rmtree(old)
        return self.path

    def abort(self) -> None:
        shutil.rmtree(self._partial, ignore_errors=True)

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(self, kind, error, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()


class DemoSet:
    """A loaded demo set: ``len``, indexing and iteration give memory-mapped episode TensorDicts.

    ``load_demos`` builds it after checking the files; it is not meant to be constructed directly.

    Args:
        path: the demo set directory.
        manifest: the parsed ``manifest.json``; its ``metadata`` becomes ``DemoSet.metadata``.
        episodes: the loaded episodes, in manifest order.

    Examples:
        >>> import numpy as np, os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "demos")
        >>> with DemoWriter(path, metadata={"task": "toy"}) as writer:
        ...     for steps in (3, 5):
        ...         obs = [{"proprio": np.zeros(7, np.float32)} for _ in range(steps + 1)]
        ...         writer.add_episode(make_episode(obs, np.ones((steps, 7)), np.zeros(steps), terminated=True))
        >>> demos = load_demos(path)
        >>> len(demos), demos.lengths, demos.metadata
        (2, [4, 6], {'task': 'toy'})
        >>> [episode["is_last"].sum().item() for episode in demos], demos[1]["proprio"].shape
        ([1, 1], torch.Size([6, 7]))
    """

    def __init__(self, path: Path, manifest: dict, episodes: list[TensorDict]):
        self.path, self.metadata = path, manifest["metadata"]
        self._episodes = episodes

    @property
    def lengths(self) -> list[int]:
        """Rows (``T + 1``) per episode."""
        return [int(episode.batch_size[0]) for episode in self._episodes]

    @property
    def camera_sizes(self) -> tuple:
        """The (front, wrist) camera sizes the demos were recorded at, from the metadata's ``image_size`` and
        ``wrist_image_size``: an int for a square camera, else [height, width]. An env that feeds an encoder
        trained on these demos must render at these sizes; a ``KeyError`` names what the metadata lacks."""
        missing = [key for key in ("image_size", "wrist_image_size") if key not in self.metadata]
        if missing:
            raise KeyError(
                f"the demos at {self.path} do not record {missing} in their metadata; demo sets made by "
                "the collect_demos and record_demos recipes do"
            )
        return self.metadata["image_size"], self.metadata["wrist_image_size"]

    def __len__(self) -> int:
        return len(self._episodes)

    def __getitem__(self, index: int) -> TensorDict:
        return self._episodes[index]

    def __iter__(self):
        return iter(self._episodes)


def load_demos(path: str | Path, min_length: int | None = None, verify: str = "checksum") -> DemoSet:
    """Opens a demo set written by ``DemoWriter``, checking it before any data is used.

    Args:
        path: the demo set directory.
        min_length: if given, every episode must have at least this many rows (e.g. the keyframe budget H).
        verify: ``"checksum"`` (sizes and CRC-32 of every file: catches truncation and corruption) or ``"size"``
            (sizes only: fast on very large sets).

    Raises:
        DemoFormatError: naming the file and the episode, for a missing, empty, corrupt or truncated demo set, a
            key missing from an episode, or an episode shorter than ``min_length``.
    """
    if verify not in ("checksum", "size"):
        raise ValueError(f"verify must be 'checksum' or 'size', got {verify!r}")
    path = Path(path)
    manifest_file = path / "manifest.json"
    if not manifest_file.is_file():
        raise DemoFormatError(f"{manifest_file}: not found; {path} is not a demo set")
    try:
        manifest = json.loads(manifest_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DemoFormatError(f"{manifest_file}: corrupt manifest ({error})") from None
    if manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
        raise DemoFormatError(f"{manifest_file}: not a {FORMAT} v{VERSION} manifest")
    if not manifest.get("episodes"):
        raise DemoFormatError(f"{manifest_file}: the demo set is empty")
    episodes = []
    for index, entry in enumerate(manifest["episodes"]):
        episode_dir = path / "episodes" / entry["name"]
        where = f"episode {index} ({episode_dir})"
        keys = [tuple(k) if isinstance(k, list) else k for k in map(json.loads, entry["keys"])]
        for key, file in _leaf_files(episode_dir, keys).items():
            expected = entry["keys"][json.dumps(list(key) if isinstance(key, tuple) else key)]
            if not file.is_file():
                raise DemoFormatError(f"{file}: missing ({where}, key {key!r})")
            if file.stat().st_size != expected["bytes"]:
                raise DemoFormatError(
                    f"{file}: truncated or wrong size, {file.stat().st_size} bytes instead of "
                    f"{expected['bytes']} ({where}, key {key!r})"
                )
            if verify == "checksum" and _crc32(file) != expected["crc32"]:
                raise DemoFormatError(f"{file}: corrupt, checksum mismatch ({where}, key {key!r})")
        try:
            episode = TensorDict.load_memmap(episode_dir)
        except Exception as error:  # tensordict raises many kinds here; all mean the same to the user
            raise DemoFormatError(f"{episode_dir}: cannot be read ({where}): {error}") from None
        if int(episode.batch_size[0]) != entry["length"]:
            raise DemoFormatError(f"{episode_dir}: {episode.batch_size[0]} rows instead of {entry['length']} ({where})")
        if min_length is not None and entry["length"] < min_length:
            raise DemoFormatError(
                f"{episode_dir}: {entry['length']} rows, fewer than the {min_length} required ({where})"
            )
        episodes.append(episode)
    return DemoSet(path, manifest, episodes)


def manifest_differences(kept: dict, made: dict) -> list[str]:
    """Where two demo sets' manifests (parsed ``manifest.json``) differ: each metadata entry, and the arrays that
    differ (checksum, shape or dtype) with how many episodes they differ in; empty where both hold the same demos.

    A demo set made again from the same seeds on another machine tells by this whether the physics moved (proprio,
    action) or the rendering alone (the camera images).

    Examples:
        >>> episode = {"name": "000000", "length": 2, "keys": {'"image"': {"crc32": 1}, '"action"': {"crc32": 2}}}
        >>> kept = {"metadata": {"task": "t", "seeds": [0]}, "episodes": [episode]}
        >>> made = {"metadata": {"task": "t", "seeds": [0]},
        ...         "episodes": [{**episode, "keys": {**episode["keys"], '"image"': {"crc32": 3}}}]}
        >>> manifest_differences(kept, made)
        ['"image": 1 of 1 episodes differ (first: 000000)']
        >>> manifest_differences(kept, kept)
        []
    """
    lines = [
        f"metadata {key}: {str(before)[:60]} -> {str(after)[:60]}"
        for key, (before, after) in settings_differences(kept["metadata"], made["metadata"]).items()
    ]
    if len(kept["episodes"]) != len(made["episodes"]):
        lines.append(f"{len(kept['episodes'])} episodes -> {len(made['episodes'])}")
    differing = {}  # array -> names of the episodes it differs in
    for before, after in zip(kept["episodes"], made["episodes"]):
        for key in sorted(set(before["keys"]) | set(after["keys"])):
            if before["keys"].get(key) != after["keys"].get(key):
                differing.setdefault(key, []).append(after["name"])
    pairs = min(len(kept["episodes"]), len(made["episodes"]))
    lines += [f"{key}: {len(names)} of {pairs} episodes differ (first: {names[0]})" for key, names in differing.items()]
    return lines
