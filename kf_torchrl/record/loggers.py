"""Training logs: scalars to CSV (and wandb, offline) through TorchRL's loggers, and one row per training episode."""

from __future__ import annotations

from pathlib import Path

import torch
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
    """One row per finished training episode: success, length, share and number of intervened (human) steps,
    return, env steps and seconds at its end, and what ended it. An episode may span collector batches. The return
    shows how far a reward agrees with success: what it pays the failed episodes against the successful ones.

    ``ended_by`` is ``"success"`` where the env's ``is_success`` is set on the last step (the verification: in
    simulation the env's success plays the person's verdict), ``"stages"`` where the keyframe reward completed all
    its stages (``keyframe_success``) without it and the episode terminated there (the paper's episode rule),
    ``"time_limit"`` otherwise. Batches without ``keyframe_success`` (the sparse reward) end by success or time
    limit only.

    Args:
        rows: rows logged before (a resumed run's).
        open_episode: the episode still open when they were logged (``open_episode`` then), which the next batches
            continue: a run recovering the batches it collected after its checkpoint counts that episode whole.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([False, True, False]).unsqueeze(-1)
        >>> batch = TensorDict({"intervened": torch.tensor([True, False, False]), "next": {
        ...     "done": done, "is_success": done.clone(), "reward": torch.ones(3, 1)}}, [3])
        >>> log = EpisodeLog()
        >>> log.add(batch, frames_before=0, seconds=1.0)
        >>> log.rows[0]["success"], log.rows[0]["length"], log.rows[0]["return"], log.rows[0]["ended_by"]
        (True, 2, 2.0, 'success')
        >>> list(log.rows[0])
        ['frames', 'seconds', 'success', 'length', 'intervention_rate', 'human_steps', 'return', 'ended_by']
    """

    def __init__(self, rows: list[dict] | None = None, open_episode: list | None = None):
        self.rows = [] if rows is None else rows  # the caller's list itself: a checkpoint may hold it
        self._steps, self._intervened, self._return = open_episode or (0, 0, 0.0)

    @property
    def open_episode(self) -> list:
        """The episode not finished yet: ``[steps, intervened steps, return]`` so far."""
        return [self._steps, self._intervened, self._return]

    def add(self, batch: TensorDictBase, frames_before: int, seconds: float) -> None:
        """Adds the episodes that end in ``batch`` (a flat collector batch) and carries the unfinished one over."""
        done, success = batch["next", "done"].reshape(-1), batch["next", "is_success"].reshape(-1)
        intervened, reward, start = batch["intervened"].reshape(-1), batch["next", "reward"].reshape(-1), 0
        stages = batch.get(("next", "keyframe_success"), None)
        stages = torch.zeros_like(done) if stages is None else stages.reshape(-1)
        # Completed stages ended the episode only if it terminated there: without the episode rule the stage
        # success latches and the episode runs on to the time limit, which ended it.
        terminated = batch.get(("next", "terminated"), None)
        stages = stages if terminated is None else stages & terminated.reshape(-1)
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
                    "human_steps": self._intervened,
                    "return": self._return,
                    "ended_by": "success" if success[end - 1] else "stages" if stages[end - 1] else "time_limit",
                }
            )
            self._steps, self._intervened, self._return, start = 0, 0, 0.0, end
        self._steps += len(done) - start
        self._intervened += int(intervened[start:].sum())
        self._return += float(reward[start:].sum())
