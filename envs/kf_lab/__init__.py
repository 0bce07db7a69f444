"""kf_lab: simulated laboratory manipulation tasks (MuJoCo, Gymnasium API) for kf_torchrl.

Importing the package registers one Gymnasium id per task under the ``kf_lab/`` namespace::

    import gymnasium as gym, kf_lab
    env = gym.make("kf_lab/PetriDishDelidding-v0", image_size=128)

The observation and action conventions are documented in ``kf_lab.conventions``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering on a headless machine; must precede mujoco

import gymnasium as gym

from .conventions import ActionScale, Workspace
from .env import LabEnv
from .experts import (
    EXPERT,
    EXPERT_LEVELS,
    EXPERT_VERSION,
    NON_EXPERT,
    Episode,
    ExpertConfig,
    FailureMode,
    ScriptedExpert,
    expert_stage_steps,
    run_expert_episode,
)
from .tasks import (
    PAPER_TASKS,
    PROTOCOL_TASKS,
    TASK_NAMES,
    TASKS,
    VARIANT_TASKS,
    Difficulty,
    LabTask,
    difficulty_record,
    make_task,
)

ENV_IDS = {
    "petri_dish_delidding": "kf_lab/PetriDishDelidding-v0",
    "centrifuge_tube_loading": "kf_lab/CentrifugeTubeLoading-v0",
    "liquid_transfer": "kf_lab/LiquidTransfer-v0",
    "tip_attachment": "kf_lab/TipAttachment-v0",
    "pipetting_protocol": "kf_lab/PipettingProtocol-v0",
    "sample_run": "kf_lab/SampleRun-v0",
    "liquid_transfer_wide_tube": "kf_lab/LiquidTransferWideTube-v0",
    "petri_dish_delidding_tight_grasp": "kf_lab/PetriDishDeliddingTightGrasp-v0",
    "pipetting_protocol_wide_tolerances": "kf_lab/PipettingProtocolWideTolerances-v0",
}

for _name, _task in TASKS.items():
    if ENV_IDS[_name] not in gym.registry:
        gym.register(
            id=ENV_IDS[_name],
            entry_point="kf_lab.env:LabEnv",
            kwargs={"task": _name},
            max_episode_steps=_task.max_episode_steps,
        )

__all__ = [
    "ENV_IDS",
    "TASKS",
    "TASK_NAMES",
    "PAPER_TASKS",
    "PROTOCOL_TASKS",
    "VARIANT_TASKS",
    "ActionScale",
    "Workspace",
    "LabEnv",
    "LabTask",
    "Difficulty",
    "make_task",
    "difficulty_record",
    "ScriptedExpert",
    "ExpertConfig",
    "EXPERT",
    "NON_EXPERT",
    "EXPERT_LEVELS",
    "EXPERT_VERSION",
    "FailureMode",
    "Episode",
    "run_expert_episode",
    "expert_stage_steps",
]
