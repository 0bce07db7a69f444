"""``DemoOnlineReplay``: the demo/online replay mix of HIL-SERL and HIL-ConRFT, over TorchRL's own buffers.

Two ``TensorDictReplayBuffer``\\ s (``LazyTensorStorage``, ``RandomSampler``) hold the demonstrations and the
online transitions. Every sampled batch takes a fixed share of its rows from each, so the few demos are not drowned
by the online data as it grows. Human interventions recorded online are demonstrations too: ``extend`` routes them
to the demo buffer (and, as in HIL-SERL, to the online buffer as well).

Why not ``torchrl.data.OfflineToOnlineReplayBuffer``: in TorchRL 0.15 it has no ``state_dict`` nor ``dumps``, so a
run using it cannot be checkpointed and resumed, and it cannot route rows to the offline side by a flag.

Demos are never overwritten: adding more than ``demo_capacity`` demo rows raises. The online buffer is first in,
first out, as TorchRL's round-robin writer makes it: once full, each new row replaces the oldest one.

Sampling draws indices from torch's global RNG (TorchRL's ``RandomSampler`` does), so ``torch.manual_seed`` makes it
reproducible.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

from .._validation import positive_int

FORMAT = "kf_torchrl.demo_online_replay"
VERSION = 1
METADATA_FILE = "demo_online_replay.json"
# TorchRL's writer stores each row's position in its buffer under "index"; "from_demo" is added to sampled batches.
RESERVED_KEYS = ("index", "from_demo")


@dataclass(frozen=True)
class ExtendCounts:
    """How many rows one write added to each buffer (an intervened row routed to both counts in both).

    Examples:
        >>> counts = ExtendCounts(online=8, demo=2)
        >>> counts.online + counts.demo
        10
    """

    online: int
    demo: int


def _make_buffer(capacity: int) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), sampler=RandomSampler())


def _schema(td: TensorDictBase) -> dict:
    """Per leaf key: the shape of one row and the dtype, which every row of both buffers must share."""
    return {
        key: (tuple(getattr(value, "shape", ())[1:]), getattr(value, "dtype", None))
        for key, value in td.items(include_nested=True, leaves_only=True)
        if key not in RESERVED_KEYS
    }


class DemoOnlineReplay:
    """A demo buffer and an online buffer, sampled together with a fixed fraction of demo rows per batch.

    ``sample(B)`` returns ``round(demo_fraction * B)`` demo rows (Python's rounding, half to even) followed by the
    other online rows, with a bool entry ``"from_demo"`` of shape ``[B]`` telling them apart, and TorchRL's
    ``"index"`` entry, each row's position in its own buffer. While one buffer is still empty all rows come from the
    other (demo-only sampling before the first online step, whatever ``demo_fraction``).

    Demo and online rows must carry the same entries, with the same per-row shapes and dtypes, so that a batch
    concatenates without dropping anything; writes that differ are refused. If collector data carries the
    ``intervention_key``, give offline demos that entry too (all ``True``).

    Args:
        demo_capacity: most demo rows ever held; exceeding it raises, demos are never overwritten.
        online_capacity: most online rows held; beyond it the oldest are overwritten first (FIFO).
        demo_fraction: share of each sampled batch drawn from the demo buffer, in ``[0, 1]``.
        batch_size: default batch size of :meth:`sample`.
        intervention_key: bool entry, of shape ``[N]`` or ``[N, 1]`` once flattened, marking online rows a human
            took over; those rows go to the demo buffer. Data without it has no interventions.
        interventions_to_online: also put intervened rows into the online buffer, as HIL-SERL does.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> def rows(n, intervened=False):
        ...     return TensorDict({"obs": torch.randn(n, 3), "intervened": torch.full((n,), intervened)}, [n])
        >>> replay = DemoOnlineReplay(demo_capacity=100, online_capacity=1000, batch_size=8)
        >>> replay.add_demos(rows(20, intervened=True))
        ExtendCounts(online=0, demo=20)
        >>> replay.sample()["from_demo"].all().item()  # no online data yet: demo rows only
        True
        >>> collected = TensorDict({"obs": torch.randn(2, 5, 3), "intervened": torch.zeros(2, 5, dtype=torch.bool)},
        ...                        [2, 5])  # [n_envs, T]
        >>> collected["intervened"][0, 4] = True
        >>> replay.extend(collected)
        ExtendCounts(online=10, demo=1)
        >>> len(replay), replay.num_demo, replay.num_online
        (31, 21, 10)
        >>> replay.sample()["from_demo"].tolist()
        [True, True, True, True, False, False, False, False]
    """

    def __init__(
        self,
        demo_capacity: int,
        online_capacity: int,
        *,
        demo_fraction: float = 0.5,
        batch_size: int | None = None,
        intervention_key: NestedKey = "intervened",
        interventions_to_online: bool = True,
    ):
        self.demo_capacity = positive_int("demo_capacity", demo_capacity)
        self.online_capacity = positive_int("online_capacity", online_capacity)
        if (
            isinstance(demo_fraction, bool)
            or not isinstance(demo_fraction, (int, float))
            or not math.isfinite(demo_fraction)
            or not 0 <= demo_fraction <= 1
        ):
            raise ValueError(f"demo_fraction must be a number in [0, 1], got {demo_fraction!r}")
        self.demo_fraction = float(demo_fraction)
        self.batch_size = None if batch_size is None else positive_int("batch_size", batch_size)
        if not isinstance(interventions_to_online, bool):
            raise TypeError(f"interventions_to_online must be a bool, got {interventions_to_online!r}")
        self.intervention_key = intervention_key
        self.interventions_to_online = interventions_to_online
        self._demo = _make_buffer(self.demo_capacity)
        self._online = _make_buffer(self.online_capacity)

    @property
    def num_demo(self) -> int:
        """Rows in the demo buffer."""
        return len(self._demo)

    @property
    def num_online(self) -> int:
        """Rows in the online buffer (at most ``online_capacity``: older ones were overwritten)."""
        return len(self._online)

    def __len__(self) -> int:
        return self.num_demo + self.num_online

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(demo={self.num_demo}/{self.demo_capacity}, "
            f"online={self.num_online}/{self.online_capacity}, demo_fraction={self.demo_fraction})"
        )

    # ----------------------------------------------------------------------------------------------- writing

    def add_demos(self, td: TensorDictBase) -> ExtendCounts:
        """Adds a flat batch ``[N]`` of demonstration transitions to the demo buffer.

        Raises:
            ValueError: ``td`` is not flat, does not match the stored rows, or would overflow ``demo_capacity``
                (nothing is written then).
        """
        self._check_input(td, "add_demos")
        if td.batch_dims != 1:
            raise ValueError(
                f"add_demos takes a flat batch of transitions [N], got batch size "
                f"{tuple(td.batch_size)}; flatten it with td.reshape(-1)"
            )
        self._check_schema(td, "add_demos")
        self._check_demo_room(td.batch_size[0])
        self._write(self._demo, td)
        return ExtendCounts(online=0, demo=td.batch_size[0])

    def extend(self, td: TensorDictBase) -> ExtendCounts:
        """Adds online transitions (any batch shape, e.g. a collector's ``[n_envs, T]``, flattened in row-major order).

        Rows whose ``intervention_key`` is true go to the demo buffer, and to the online buffer too when
        ``interventions_to_online``; the others go to the online buffer only. The rows keep every entry, the
        intervention flag included.

        Raises:
            ValueError: the data does not match the stored rows or its intervened rows would overflow
                ``demo_capacity`` (nothing is written then).
            TypeError: the intervention entry is not bool.
        """
        self._check_input(td, "extend")
        if td.batch_dims == 0:
            raise ValueError("extend takes a batch of transitions, got a TensorDict with an empty batch size")
        flat = td.reshape(-1)
        self._check_schema(flat, "extend")
        intervened = self._intervened(flat)
        if intervened is None:
            demo_rows, online_rows = flat[:0], flat
        else:
            demo_rows = flat[intervened]
            online_rows = flat if self.interventions_to_online else flat[~intervened]
        self._check_demo_room(demo_rows.batch_size[0])
        self._write(self._demo, demo_rows)
        # One write never holds more than a capacity's worth of rows: TorchRL would otherwise assign duplicate
        # positions in one indexing call, whose outcome torch leaves undefined. In chunks, FIFO order is exact.
        for chunk in online_rows.split(self.online_capacity):
            self._write(self._online, chunk)
        return ExtendCounts(online=online_rows.batch_size[0], demo=demo_rows.batch_size[0])

    def _intervened(self, flat: TensorDictBase) -> torch.Tensor | None:
        if self.intervention_key not in flat.keys(include_nested=True):
            return None
        flag = flat.get(self.intervention_key)
        rows = flat.batch_size[0]
        if not isinstance(flag, torch.Tensor) or flag.dtype != torch.bool:
            raise TypeError(
                f"{self.intervention_key!r} must be a bool tensor, got {getattr(flag, 'dtype', type(flag).__name__)}"
            )
        if flag.shape == (rows, 1):
            flag = flag.squeeze(-1)
        if flag.shape != (rows,):
            raise ValueError(
                f"{self.intervention_key!r} must have one flag per row, shape [N] or [N, 1] once "
                f"flattened, got {tuple(flag.shape)} for {rows} rows"
            )
        return flag

    def _check_input(self, td, method: str) -> None:
        if not isinstance(td, TensorDictBase):
            raise TypeError(f"{method} takes a TensorDict, got {type(td).__name__}")
        reserved = [key for key in RESERVED_KEYS if key in td.keys()]
        if reserved:
            raise ValueError(
                f"{method}: the entries {reserved} are reserved (TorchRL writes each row's buffer "
                f"position to 'index', sample() adds 'from_demo'); drop them with td.exclude(...)"
            )

    def _check_schema(self, td: TensorDictBase, method: str) -> None:
        expected = self._stored_schema()
        if expected is None or td.numel() == 0:
            return
        schema = _schema(td)
        if schema != expected:
            missing = sorted(map(str, expected.keys() - schema.keys()))
            extra = sorted(map(str, schema.keys() - expected.keys()))
            changed = sorted(
                f"{key}: {schema[key]} instead of {expected[key]}"
                for key in schema.keys() & expected.keys()
                if schema[key] != expected[key]
            )
            raise ValueError(
                f"{method}: the rows do not match those already stored (demo and online rows must "
                f"share entries, per-row shapes and dtypes): missing {missing}, unexpected {extra}, "
                f"changed {changed}"
            )

    def _stored_schema(self) -> dict | None:
        for buffer in (self._demo, self._online):
            if len(buffer):
                return _schema(buffer[:1])
        return None

    def _check_demo_room(self, rows: int) -> None:
        if self.num_demo + rows > self.demo_capacity:
            raise ValueError(
                f"adding {rows} demo rows to the {self.num_demo} held would exceed "
                f"demo_capacity={self.demo_capacity}; demos are never overwritten, so nothing was "
                f"written: build the replay with a larger demo_capacity"
            )

    @staticmethod
    def _write(buffer: TensorDictReplayBuffer, rows: TensorDictBase) -> None:
        if rows.batch_size[0]:
            # TorchRL's writer sets "index" on the TensorDict it is given: hand it a shallow copy, never the caller's.
            buffer.extend(rows.copy())

    # ----------------------------------------------------------------------------------------------- sampling

    def sample(self, batch_size: int | None = None) -> TensorDictBase:
        """Samples ``batch_size`` rows with replacement: the demo rows first, then the online ones.

        Args:
            batch_size: rows to return; the constructor's ``batch_size`` when omitted.

        Raises:
            RuntimeError: both buffers are empty.
        """
        batch_size = self.batch_size if batch_size is None else batch_size
        if batch_size is None:
            raise ValueError("sample() needs a batch_size, here or at construction")
        positive_int("batch_size", batch_size)
        if not len(self):
            raise RuntimeError("cannot sample from an empty DemoOnlineReplay: add demos or online data first")
        if not self.num_online:
            n_demo = batch_size
        elif not self.num_demo:
            n_demo = 0
        else:
            n_demo = round(self.demo_fraction * batch_size)
        parts = [buffer.sample(n) for buffer, n in ((self._demo, n_demo), (self._online, batch_size - n_demo)) if n]
        batch = torch.cat(parts) if len(parts) > 1 else parts[0]
        from_demo = torch.zeros(batch_size, dtype=torch.bool, device=batch.device)
        from_demo[:n_demo] = True
        batch.set("from_demo", from_demo)
        return batch

    # ----------------------------------------------------------------------------------------------- saving

    def _metadata(self) -> dict:
        key = self.intervention_key
        return {
            "format": FORMAT,
            "version": VERSION,
            "config": {
                "demo_capacity": self.demo_capacity,
                "online_capacity": self.online_capacity,
                "demo_fraction": self.demo_fraction,
                "batch_size": self.batch_size,
                "intervention_key": key if isinstance(key, str) else list(key),
                "interventions_to_online": self.interventions_to_online,
            },
            "counts": {"demo": self.num_demo, "online": self.num_online},
        }

    def _check_metadata(self, metadata, source: str) -> dict:
        if (
            not isinstance(metadata, dict)
            or metadata.get("format") != FORMAT
            or not isinstance(metadata.get("config"), dict)
            or not isinstance(metadata.get("counts"), dict)
        ):
            raise ValueError(f"{source} is not a DemoOnlineReplay save")
        if metadata.get("version") != VERSION:
            raise ValueError(
                f"{source} has format version {metadata.get('version')!r}; this build reads version {VERSION}"
            )
        config = metadata["config"]
        for name in ("demo_capacity", "online_capacity"):
            if config[name] != getattr(self, name):
                raise ValueError(
                    f"{source} was saved with {name}={config[name]} but this replay has "
                    f"{name}={getattr(self, name)}; build it with the saved capacities to restore it"
                )
        return metadata["counts"]

    def _swap_in(self, demo: TensorDictReplayBuffer, online: TensorDictReplayBuffer, counts: dict, source: str) -> None:
        if (len(demo), len(online)) != (counts["demo"], counts["online"]):
            raise ValueError(
                f"{source} is inconsistent: it records {counts['demo']} demo and {counts['online']} "
                f"online rows but holds {len(demo)} and {len(online)}"
            )
        self._demo, self._online = demo, online

    def dumps(self, path: str | Path) -> None:
        """Saves both buffers under ``path`` (subfolders ``demo/`` and ``online/``) with the config and counts.

        The settings other than the capacities (``demo_fraction``, ``batch_size``...) are recorded but not
        restored by :meth:`loads`: they belong to the replay being built, which may change them on resuming.
        """
        path = Path(path).absolute()
        path.mkdir(parents=True, exist_ok=True)
        metadata_file = path / METADATA_FILE
        # The metadata is written last, so a save interrupted halfway is never taken for a complete one.
        metadata_file.unlink(missing_ok=True)
        for name, buffer in (("demo", self._demo), ("online", self._online)):
            if len(buffer):  # TorchRL cannot dump a storage that was never written to; the counts say it is empty
                buffer.dumps(path / name)
        temporary = metadata_file.with_suffix(".partial")
        temporary.write_text(json.dumps(self._metadata(), indent=2))
        os.replace(temporary, metadata_file)

    def loads(self, path: str | Path) -> None:
        """Restores what :meth:`dumps` saved: every row, the counts and the online write position.

        Raises:
            ValueError: ``path`` holds no complete save, or one made with other capacities; the replay is left
                unchanged then.
        """
        path = Path(path).absolute()
        metadata_file = path / METADATA_FILE
        if not metadata_file.is_file():
            raise ValueError(f"{path} holds no complete DemoOnlineReplay save ({METADATA_FILE} is missing)")
        try:
            metadata = json.loads(metadata_file.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"{metadata_file} is corrupt: {error}") from error
        counts = self._check_metadata(metadata, str(path))
        # Load into new buffers and swap them in only once complete, so a failed load leaves this replay as it was.
        demo, online = _make_buffer(self.demo_capacity), _make_buffer(self.online_capacity)
        for name, buffer in (("demo", demo), ("online", online)):
            if counts[name]:
                buffer.loads(path / name)
        self._swap_in(demo, online, counts, str(path))

    def dump(self, path: str | Path) -> None:
        """Alias of :meth:`dumps`; ``torchrl.checkpoint.Checkpoint`` saves through it."""
        self.dumps(path)

    def load(self, path: str | Path) -> None:
        """Alias of :meth:`loads`; ``torchrl.checkpoint.Checkpoint`` restores through it."""
        self.loads(path)

    def _torchrl_checkpoint_detach_from_load_path(self) -> None:
        # Checkpoint calls this after loading from an archive, whose files are temporary.
        for buffer in (self._demo, self._online):
            buffer._torchrl_checkpoint_detach_from_load_path()

    def state_dict(self) -> dict:
        """The config, counts and both buffers' TorchRL state dicts (``None`` for an empty buffer).

        As with ``nn.Module.state_dict``, its tensors share memory with the buffers: save or clone it before
        writing more.
        """
        state = self._metadata()
        state["demo"] = self._demo.state_dict() if self.num_demo else None
        state["online"] = self._online.state_dict() if self.num_online else None
        return state

    def load_state_dict(self, state_dict: dict) -> None:
        """Restores what :meth:`state_dict` returned; same checks and guarantees as :meth:`loads`."""
        counts = self._check_metadata(state_dict, "the state dict")
        demo, online = _make_buffer(self.demo_capacity), _make_buffer(self.online_capacity)
        for name, buffer in (("demo", demo), ("online", online)):
            if counts[name]:
                buffer.load_state_dict(state_dict[name])
        self._swap_in(demo, online, counts, "the state dict")
