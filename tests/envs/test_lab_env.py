"""The kf_lab task suite: specs, experts, rendering, bad inputs. Parametrised over every registered task."""

import kf_lab
from kf_lab.tasks import ProtocolTask

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.data import Categorical, Unbounded
from torchrl.envs import GymEnv
from torchrl.envs.gym_like import default_info_dict_reader
from torchrl.envs.utils import check_env_specs

TASKS = kf_lab.TASK_NAMES


def ground_truth_reader(task: str):
    """Reads the simulator's ground truth from ``info`` into the tensordict, with specs."""
    flags = ["is_success"] + [f"failure_{mode}" for mode in kf_lab.TASKS[task].failure_modes]
    spec = {key: Categorical(2, shape=(), dtype=torch.bool) for key in flags}
    spec["stage"] = Unbounded(shape=(), dtype=torch.int64)
    return default_info_dict_reader(["stage", *flags], spec=spec)


@pytest.mark.parametrize("task", TASKS)
def test_check_env_specs_state(task):
    env = GymEnv(kf_lab.ENV_IDS[task], obs_mode="state")
    env.set_info_dict_reader(ground_truth_reader(task))
    check_env_specs(env, seed=0)
    assert set(env.observation_spec.keys()) >= {"proprio", "object_state", "stage", "is_success"}
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_check_env_specs_pixels(task):
    env = GymEnv(kf_lab.ENV_IDS[task], image_size=32, wrist_image_size=(24, 20))
    check_env_specs(env, seed=0)
    rollout = env.rollout(3)
    assert rollout["image"].shape == (3, 32, 32, 3) and rollout["image"].dtype == torch.uint8
    assert rollout["wrist_image"].shape == (3, 24, 20, 3) and rollout["wrist_image"].dtype == torch.uint8
    env.close()


EXPERT_SEEDS = range(20)
PROTOCOL_SEEDS = range(8)  # episodes 3-5 times as long


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("level, minimum", [("expert", 0.95), ("non_expert", 0.8)])
def test_scripted_expert_success_rate(task, level, minimum):
    env = gym.make(kf_lab.ENV_IDS[task], obs_mode="state")
    expert = kf_lab.ScriptedExpert(env, level)
    seeds = PROTOCOL_SEEDS if issubclass(kf_lab.TASKS[task], ProtocolTask) else EXPERT_SEEDS
    episodes = [kf_lab.run_expert_episode(env, expert, seed) for seed in seeds]
    rate = np.mean([episode.success for episode in episodes])
    assert rate >= minimum, f"{task} {level}: success {rate:.2f} < {minimum}"


@pytest.mark.parametrize("task", TASKS)
def test_stages_advance_in_order_on_a_successful_rollout(task):
    env = gym.make(kf_lab.ENV_IDS[task], obs_mode="state")
    expert = kf_lab.ScriptedExpert(env, "expert", seed=0)
    _, info = env.reset(seed=0)
    stages = [int(info["stage"])]
    for _ in range(env.unwrapped.task.max_episode_steps):
        _, _, terminated, truncated, info = env.step(expert.act())
        stages.append(int(info["stage"]))
        if terminated or truncated:
            break
    assert info["is_success"]
    assert stages[0] == 0 and stages[-1] == len(kf_lab.TASKS[task].stages)
    assert np.all(np.diff(stages) >= 0), "the ground-truth stage never goes back"
    assert set(stages) == set(range(len(kf_lab.TASKS[task].stages) + 1)), "every stage is visited"
    assert info["stage_name"] == "done" == kf_lab.TASKS[task].stage_name(stages[-1])


def test_stage_name_is_the_same_on_the_class_and_an_instance():
    """A robot env holds the task's class, the lab env an instance: both name a stage the way info() does."""
    env = gym.make(kf_lab.ENV_IDS["petri_dish_delidding"], obs_mode="state")
    _, info = env.reset(seed=0)
    task_class = kf_lab.TASKS["petri_dish_delidding"]
    assert info["stage_name"] == env.unwrapped.task.stage_name(0) == task_class.stage_name(0) == "Reach"
    assert [task_class.stage_name(i) for i in range(5)] == ["Reach", "Grasp", "Lift", "Relocate", "done"]
    with pytest.raises(IndexError, match="not 5"):
        task_class.stage_name(5)


@pytest.mark.parametrize("task", TASKS)
def test_reset_is_seeded_and_randomised(task):
    env = gym.make(kf_lab.ENV_IDS[task], obs_mode="state")
    first, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    other, _ = env.reset(seed=4)
    np.testing.assert_array_equal(first["object_state"], again["object_state"])
    assert not np.array_equal(first["object_state"], other["object_state"])


@pytest.mark.parametrize("task", TASKS)
def test_rendering_changes_with_the_scene(task):
    env = gym.make(kf_lab.ENV_IDS[task], image_size=48, wrist_image_size=32)
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (48, 48, 3) and obs["image"].dtype == np.uint8
    assert obs["wrist_image"].shape == (32, 32, 3) and obs["wrist_image"].dtype == np.uint8
    assert obs["image"].std() > 5, "the front camera sees a scene, not a flat colour"
    moved = obs
    for _ in range(5):
        moved, *_ = env.step(np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0]))
    assert np.abs(moved["image"].astype(int) - obs["image"]).mean() > 0.5
    assert np.abs(moved["wrist_image"].astype(int) - obs["wrist_image"]).mean() > 0.5
    env.close()


def test_bad_inputs_raise_clear_errors():
    env = gym.make(kf_lab.ENV_IDS[TASKS[0]], obs_mode="state").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([0, 0, np.nan, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([0, 0, np.inf, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="unknown task"):
        kf_lab.LabEnv(task="no_such_task")
    with pytest.raises(ValueError, match="renderer"):
        kf_lab.LabEnv(image_size=4096)
    with pytest.raises(ValueError, match="renderer"):
        kf_lab.LabEnv(wrist_image_size=(0, 64))
    with pytest.raises(ValueError, match="obs_mode"):
        kf_lab.LabEnv(obs_mode="depth")
    with pytest.raises(TypeError, match="expects a"):
        kf_lab.make_task(TASKS[0], kf_lab.Difficulty())


@pytest.mark.parametrize(
    "value, message",
    [
        (-1, "must be finite and >= 0, got -1"),
        (float("nan"), "must be finite and >= 0, got nan"),
        (float("inf"), "must be finite and >= 0, got inf"),
        (True, "must be a number, got True"),
        ("0.03", "must be a number, got '0.03'"),
    ],
)
def test_difficulty_checks_numbers_of_any_type(value, message):
    with pytest.raises(ValueError, match=f"object_range {message}"):
        kf_lab.Difficulty(object_range=value)
    with pytest.raises(ValueError, match=f"PetriDishDifficulty.min_lift {message}"):
        kf_lab.tasks.PetriDishDifficulty(min_lift=value)
    assert kf_lab.Difficulty(object_range=0).object_range == 0  # an int in range is fine


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("gain", float("nan"), "gain must be finite and > 0"),
        ("gain", float("inf"), "gain must be finite and > 0"),
        ("gain", 0.0, "gain must be finite and > 0"),
        ("detour_size", float("inf"), "detour_size must be finite"),
        ("detour_size", float("nan"), "detour_size must be finite"),
        ("detour_size", -0.01, "detour_size must be finite"),
        ("noise", float("nan"), "noise must be in"),
        ("pause_prob", float("nan"), "pause_prob must be a probability"),
        ("gain", True, "gain must be a number"),
        ("pause_steps", (2.5, 4), "pause_steps must be"),
        ("detour_steps", (2,), "detour_steps must be"),
    ],
)
def test_expert_config_rejects_non_finite_and_out_of_range_values(field, value, message):
    with pytest.raises(ValueError, match=f"ExpertConfig.{message}"):
        kf_lab.ExpertConfig(**{field: value})


@pytest.mark.parametrize(
    "low, high, message",
    [
        ((0,), (0.2, 0.2, 0.3), "Workspace.low must be 3 finite numbers"),
        ((-0.2, -0.2, 0.0), (0.2, 0.2, 0.3, 0.4), "Workspace.high must be 3 finite numbers"),
        ((float("nan"), -0.2, 0.0), (0.2, 0.2, 0.3), "Workspace.low must be 3 finite numbers"),
        ((-0.2, -0.2, 0.0), (0.2, float("inf"), 0.3), "Workspace.high must be 3 finite numbers"),
        ((-0.2, -0.2, "a"), (0.2, 0.2, 0.3), "Workspace.low must be 3 finite numbers"),
        ((-0.2, -0.2, 0.3), (0.2, 0.2, 0.3), "must be below high"),
    ],
)
def test_workspace_rejects_bad_bounds(low, high, message):
    with pytest.raises(ValueError, match=message):
        kf_lab.Workspace(low=low, high=high)


def test_out_of_range_actions_are_clipped():
    clipped = gym.make(kf_lab.ENV_IDS[TASKS[0]], obs_mode="state").unwrapped
    reference = gym.make(kf_lab.ENV_IDS[TASKS[0]], obs_mode="state").unwrapped
    clipped.reset(seed=1)
    reference.reset(seed=1)
    big = np.array([5.0, -7.0, 3.0, 0.0, 0.0, 0.0, -9.0])
    for _ in range(3):
        a, *_ = clipped.step(big)
        b, *_ = reference.step(np.clip(big, -1, 1))
    np.testing.assert_allclose(a["proprio"], b["proprio"])
    assert np.linalg.norm(a["proprio"][:3] - np.asarray(kf_lab.TASKS[TASKS[0]].home)) <= 3 * 0.01 * np.sqrt(3) + 1e-3


def test_commanded_pose_stays_in_the_workspace():
    env = gym.make(kf_lab.ENV_IDS[TASKS[0]], obs_mode="state").unwrapped
    env.reset(seed=0)
    for _ in range(40):
        obs, *_ = env.step(np.array([1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0]))
    workspace = kf_lab.Workspace()
    np.testing.assert_array_less(obs["proprio"][:3], np.asarray(workspace.high) + 0.005)
    assert np.all(np.abs(obs["proprio"][3:5]) <= workspace.max_tilt + 0.02)


@pytest.mark.parametrize("task", TASKS)
def test_expert_stage_steps_bound_every_stage_of_the_experts_episodes(task):
    steps = kf_lab.expert_stage_steps(task, episodes=3)
    assert len(steps) == len(kf_lab.TASKS[task].stages) and min(steps) >= 1
    env = gym.make(kf_lab.ENV_IDS[task], obs_mode="state")
    counts = []  # steps spent in each stage, per episode
    for seed in range(3):
        stages = kf_lab.run_expert_episode(env, kf_lab.ScriptedExpert(env, "expert"), seed).stages[:-1]
        counts.append([stages.count(stage) for stage in range(len(steps))])
    assert tuple(np.max(counts, axis=0)) == steps
