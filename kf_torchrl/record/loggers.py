"""Training logs: scalars to CSV (and wandb, offline) through TorchRL's loggers, and one row per training episode."""

from __future__ import annotations

from pathlib import Path

from tensordict import TensorDictBase
from torchrl.record.loggers import CSVLogger, WandbLogger


class Loggers:
    """CSV (always) and wandb (offline, with ``wandb_config``) through TorchRL's loggers; every row is also kept in
    ``history`` for figures and for a resumed run.

    Args:
        output_dir: where the logs go.
        name: the experiment's name.
        wandb_config: also log to wandb in offline mode, with this run config (None: CSV only).

    Examples:
        >>> import tempfile
        >>> loggers = Loggers(tempfile.mkdtemp(), "demo")
        >>> loggers.log({"eval/success_rate": 0.5}, step=100)
        >>> loggers.history
        [{'frames': 100, 'eval/success_rate': 0.5}]
    """

    def __init__(self, output_dir: str | Path, name: str, wandb_config: dict | None = None):
        self.loggers = [CSVLogger(exp_name=name, log_dir=str(output_dir))]
        if wandb_config is not None:
            self.loggers.append(
                WandbLogger(
                    exp_name=name, offline=True, save_dir=str(output_dir), project="kf_torchrl", config=wandb_config
                )
            )
        self.history: list[dict] = []

    def log(self, row: dict, step: int) -> None:
        """Logs every scalar of ``row`` at ``step`` (env steps) and keeps the row."""
        self.history.append({"frames": step, **row})
        for logger in self.loggers:
            for key, value in row.items():
                logger.log_scalar(key, value, step=step)


class EpisodeLog:
    """One row per finished training episode: success, length, share of intervened steps, return, env steps and
    seconds at its end. An episode may span collector batches. The return shows how far a reward agrees with
    success: what it pays the failed episodes against the successful ones.

    Args:
        rows: rows logged before (a resumed run's).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([False, True, False]).unsqueeze(-1)
        >>> batch = TensorDict({"intervened": torch.tensor([True, False, False]), "next": {
        ...     "done": done, "is_success": done.clone(), "reward": torch.ones(3, 1)}}, [3])
        >>> log = EpisodeLog()
        >>> log.add(batch, frames_before=0, seconds=1.0)
        >>> log.rows
        [{'frames': 2, 'seconds': 1.0, 'success': True, 'length': 2, 'intervention_rate': 0.5, 'return': 2.0}]
    """

    def __init__(self, rows: list[dict] | None = None):
        self.rows, self._steps, self._intervened, self._return = rows or [], 0, 0, 0.0

    def add(self, batch: TensorDictBase, frames_before: int, seconds: float) -> None:
        """Adds the episodes that end in ``batch`` (a flat collector batch) and carries the unfinished one over."""
        done, success = batch["next", "done"].reshape(-1), batch["next", "is_success"].reshape(-1)
        intervened, reward, start = batch["intervened"].reshape(-1), batch["next", "reward"].reshape(-1), 0
        for end in (done.nonzero().flatten() + 1).tolist():
            self._steps += end - start
            self._intervened += int(intervened[start:end].sum())
            self._return += float(reward[start:end].sum())
            self.rows.append(
                {
                    "frames": frames_before + end,
                    "seconds": seconds,
                    "success": bool(success[end - 1]),
                    "length": self._steps,
                    "intervention_rate": self._intervened / self._steps,
                    "return": self._return,
                }
            )
            self._steps, self._intervened, self._return, start = 0, 0, 0.0, end
        self._steps += len(done) - start
        self._intervened += int(intervened[start:].sum())
        self._return += float(reward[start:].sum())
