"""``BatchJournal``: every collector batch of an online run on disk as it arrives, so that a run killed outright
(SIGKILL, power loss, the out-of-memory killer) loses at most the batch it was collecting.

A run's checkpoint holds its replay as of its last save; the journal holds the batches collected since, one file
per batch, in order. Resuming, the run loads the checkpoint and hands the journal's later batches to the replay again,
as they came. Why files appended beside the checkpoint rather than a memory-mapped replay storage
(``LazyMemmapStorage``): a storage written in place holds, after a kill, neither the checkpoint's rows (the online
buffer overwrites its oldest rows in place once full) nor a cursor or length on disk that says which rows it holds,
and intervened rows go to a second buffer; replaying whole batches onto the checkpoint rebuilds both buffers exactly,
FIFO order and routing included, through the replay's own ``extend``.

Each file is written whole: to a temporary name, flushed to disk, then renamed into place, so a file in the journal
is complete or absent. It holds the batch's tensors (loaded back with ``weights_only``: no pickled code runs) and a
small JSON-like record the caller gives (counters, clock). Its name gives the env steps before and after it, so
that a checkpoint can prune what it covers without reading anything.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from ..checkpoints import sync_folder

FORMAT = "kf_torchrl.batch_journal"
SUFFIX = ".pt"


@dataclass(frozen=True)
class JournalEntry:
    """One persisted batch: the env steps counted before it, its rows and the caller's record.

    Examples:
        >>> entry = JournalEntry(100, TensorDict({"obs": torch.zeros(20, 3)}, [20]), {"takeovers": 0})
        >>> entry.frames_after
        120
    """

    frames_before: int
    rows: TensorDictBase
    record: dict

    @property
    def frames_after(self) -> int:
        return self.frames_before + self.rows.batch_size[0]


class BatchJournal:
    """Append-only files under ``path``, one per flat batch of transitions, each named by the env steps before and
    after it.

    Args:
        path: the journal's folder (made if missing); unfinished writes left there by a killed process are removed.

    Examples:
        >>> import tempfile
        >>> journal = BatchJournal(tempfile.mkdtemp())
        >>> for start in (0, 4, 8):
        ...     _ = journal.append(TensorDict({"obs": torch.full((4, 2), float(start))}, [4]), start, {"takeovers": 1})
        >>> [(entry.frames_before, entry.rows["obs"][0, 0].item()) for entry in journal.entries(since=4)]
        [(4, 4.0), (8, 8.0)]
        >>> journal.prune(8)  # a checkpoint now covers the first 8 env steps
        2
        >>> len(journal), next(journal.entries(since=8)).record
        (1, {'takeovers': 1})
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        for unfinished in self.path.glob("*.partial"):
            unfinished.unlink()

    def __len__(self) -> int:
        return len(self._files())

    def _files(self) -> list[tuple[int, int, Path]]:
        files = []
        for file in self.path.glob(f"*{SUFFIX}"):
            before, _, after = file.stem.partition("-")
            files.append((int(before), int(after), file))
        return sorted(files)

    def append(self, rows: TensorDictBase, frames_before: int, record: dict | None = None) -> Path:
        """Writes a flat batch ``[N]`` collected after ``frames_before`` env steps, with ``record`` (ints, floats,
        strings, bools, lists and dicts of them); returns its file once it is complete on disk."""
        if rows.batch_dims != 1 or not rows.batch_size[0]:
            raise ValueError(f"append takes a non-empty flat batch [N], got batch size {tuple(rows.batch_size)}")
        frames_after = frames_before + rows.batch_size[0]
        file = self.path / f"{frames_before:012d}-{frames_after:012d}{SUFFIX}"
        partial = file.with_suffix(".partial")
        blob = {"format": FORMAT, "frames_before": frames_before, "rows": rows.to_dict(), "record": record or {}}
        with open(partial, "wb") as handle:
            torch.save(blob, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(partial, file)
        sync_folder(self.path)
        return file

    def entries(self, since: int = 0) -> Iterator[JournalEntry]:
        """The batches collected from env step ``since`` on, in order, each read as it is reached (those before it
        are skipped: a checkpoint covers them).

        Raises:
            ValueError: the batches do not follow one another from ``since`` (a batch missing, or one that
                straddles ``since``): the journal does not belong to the checkpoint it is replayed onto.
        """
        expected = since
        for before, after, file in self._files():
            if after <= since:
                continue
            if before != expected:
                raise ValueError(
                    f"{self.path}: the batch {file.name} does not follow env step {expected}; the journal does not "
                    "continue the run's checkpoint"
                )
            blob = torch.load(file, map_location="cpu", weights_only=True)
            if not isinstance(blob, dict) or blob.get("format") != FORMAT:
                raise ValueError(f"{file} is not a batch journal file")
            entry = JournalEntry(before, TensorDict(blob["rows"], batch_size=[after - before]), blob["record"])
            expected = after
            yield entry

    def prune(self, frames: int) -> int:
        """Removes the batches that end at or before env step ``frames`` (a checkpoint holds them); returns how
        many."""
        pruned = 0
        for _, after, file in self._files():
            if after <= frames:
                file.unlink()
                pruned += 1
        if pruned:
            sync_folder(self.path)
        return pruned

    def clear(self) -> None:
        """Removes every batch: a run started afresh must not replay another run's."""
        shutil.rmtree(self.path)
        self.path.mkdir(parents=True)
