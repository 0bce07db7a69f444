"""RobotEnv against a RobotServer with a simulated (and sometimes faulty) arm: the lab env's spaces and behaviour,
the client-side clipping, the watchdog, lost servers, human resets and stopping on the way out."""

import time

import kf_lab
import kf_robot
from kf_robot import (
    RESET_PROMPT,
    MotionLimits,
    OpenCVCamera,
    RobotConnectionError,
    RobotEnv,
    RobotError,
    RobotTimeoutError,
    SafetyConfig,
)

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs

from robot_fixtures import bare_arm, faulty_backend, robot_keys, serve  # noqa: F401  (fixtures)

TASK = "petri_dish_delidding"
IMAGE_SIZE, WRIST_IMAGE_SIZE = (48, 64), (32, 32)  # as robot_fixtures' backends render
HOME = np.array(kf_lab.TASKS[TASK].home)


@pytest.fixture
def robot_env():
    """Makes RobotEnvs on a port, closed after the test."""
    made = []

    def make(port, **kwargs):
        made.append(RobotEnv(port=port, task=TASK, **kwargs))
        return made[-1]

    yield make
    for env in made:
        env.close()


def action(*values):
    return np.array(values, dtype=np.float32)


def test_check_env_specs_passes_on_the_torchrl_wrapped_robot_env(faulty_backend, serve):
    env = GymEnv(kf_robot.ROBOT_ENV_ID, port=serve(faulty_backend()).port, task=TASK)
    check_env_specs(env, seed=0)
    rollout = env.rollout(4)
    assert rollout["next", "image"].shape == (4, *IMAGE_SIZE, 3) and rollout["image"].dtype == torch.uint8
    assert rollout["next", "wrist_image"].shape == (4, *WRIST_IMAGE_SIZE, 3)
    assert rollout["next", "proprio"].shape == (4, 7) and rollout["proprio"].dtype == torch.float32
    env.close()


def test_spaces_and_observations_match_the_lab_env_and_the_trajectory_is_the_same(faulty_backend, serve, robot_env):
    lab = kf_lab.LabEnv(TASK, image_size=IMAGE_SIZE, wrist_image_size=WRIST_IMAGE_SIZE)
    env = robot_env(serve(faulty_backend()).port)
    assert env.observation_space == lab.observation_space and env.action_space == lab.action_space
    (lab_obs, lab_info), (obs, info) = lab.reset(seed=5), env.reset(seed=5)
    actions = np.random.default_rng(0).uniform(-1.2, 1.2, size=(15, 7)).astype(np.float32)
    for step in range(len(actions) + 1):
        assert obs.keys() == lab_obs.keys()
        for key in obs:
            assert (obs[key].shape, obs[key].dtype) == (lab_obs[key].shape, lab_obs[key].dtype), key
        np.testing.assert_allclose(obs["proprio"], lab_obs["proprio"], atol=1e-6)
        assert info.keys() == lab_info.keys() and info["stage"] == lab_info["stage"]
        assert type(info["stage"]) is type(lab_info["stage"]) and type(info["is_success"]) is np.bool_
        if step < len(actions):
            lab_obs, _, _, _, lab_info = lab.step(actions[step])
            obs, reward, terminated, truncated, info = env.step(actions[step])
            assert reward == 0.0 and not terminated and not truncated
    lab.close()


def test_the_env_reaches_a_server_with_keys_through_its_client_keys(faulty_backend, serve, robot_env, robot_keys):
    server = serve(faulty_backend(), keys=robot_keys["server"])
    with pytest.raises(RobotConnectionError, match="one side has CURVE keys and the other none"):
        robot_env(server.port)
    env = robot_env(server.port, keys=robot_keys["client"])
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (*IMAGE_SIZE, 3) and env.step(action(1, 0, 0, 0, 0, 0, 0))[0]["proprio"].shape == (7,)


def test_registered_id_builds_with_keyword_arguments(faulty_backend, serve):
    env = gym.make(kf_robot.ROBOT_ENV_ID, port=serve(faulty_backend()).port, task=TASK, max_episode_steps=2)
    env.reset(seed=0)
    assert not env.step(action(0, 0, 0, 0, 0, 0, 0))[3]
    assert env.step(action(0, 0, 0, 0, 0, 0, 0))[3], "truncated after max_episode_steps"
    env.close()


def test_out_of_range_commands_reach_the_backend_clipped(faulty_backend, serve, robot_env):
    backend = faulty_backend()
    workspace = kf_lab.Workspace(high=(0.25, 0.2, HOME[2] + 0.015), max_tilt=0.06)
    env = robot_env(serve(backend).port, safety=SafetyConfig(workspace=workspace))
    env.reset(seed=0)
    env.step(action(3.0, -7.0, 1.0, 1.0, 0.0, -2.0, 5.0))  # clipped to [-1, 1] first
    env.step(action(0.5, 0.0, 1.0, 1.0, -1.0, 0.0, -5.0))  # z and roll then hit the workspace
    (first, first_tool), (second, second_tool) = backend.commands
    # atol: the commanded pose starts from the float32 read-back
    np.testing.assert_allclose(first, [0.01, -0.01, 0.01, 0.05, 0.0, -0.05], atol=1e-6)
    np.testing.assert_allclose(second, [0.005, 0.0, 0.005, 0.01, -0.05, 0.0], atol=1e-6)
    assert (first_tool, second_tool) == (1.0, -1.0)


def test_the_per_step_limit_caps_a_large_action_scale(faulty_backend, serve, robot_env):
    backend = faulty_backend()
    env = robot_env(
        serve(backend).port,
        action_scale=kf_lab.ActionScale(translation=0.05, rotation=0.3),
        safety=SafetyConfig(limits=MotionLimits(0.015, 0.08)),
    )
    env.reset(seed=0)
    env.step(action(1, -1, 0.2, 1, 0, 0, 0))
    np.testing.assert_allclose(backend.commands[0][0], [0.015, -0.015, 0.01, 0.08, 0, 0], atol=1e-6)


@pytest.mark.parametrize(
    "bad", [action(np.nan, 0, 0, 0, 0, 0, 0), action(0, 0, 0, 0, 0, 0, np.inf), np.zeros(6, np.float32)]
)
def test_nan_inf_and_wrong_shapes_raise_before_anything_is_sent(faulty_backend, serve, robot_env, bad):
    backend = faulty_backend()
    env = robot_env(serve(backend).port)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)
    assert backend.commands == []
    env.step(action(0, 0, 0, 0, 0, 0, 0))  # a refused action is not a fault: the episode goes on


def test_the_watchdog_stops_a_stalled_robot_and_step_refuses_until_reset(faulty_backend, serve, robot_env):
    backend = faulty_backend()
    env = robot_env(serve(backend).port, safety=SafetyConfig(response_timeout=0.1))
    env.reset(seed=0)
    backend.stall_s = 1.0
    started = time.monotonic()
    with pytest.raises(RobotTimeoutError, match="no reply to step within 0.100 s; the robot was stopped"):
        env.step(action(1, 0, 0, 0, 0, 0, 0))
    assert time.monotonic() - started < 0.7, "the watchdog must not wait for the stalled command"
    assert backend.stops == 1
    with pytest.raises(RobotError, match=r"call reset\(\) before step\(\)"):
        env.step(action(0, 0, 0, 0, 0, 0, 0))
    backend.stall_s = 0.0
    env.reset(seed=1)
    assert env.step(action(0, 0, 0, 0, 0, 0, 0))[0]["proprio"].shape == (7,)


def test_the_watchdog_stops_the_robot_on_a_stale_server_frame(faulty_backend, serve, robot_env):
    backend = faulty_backend()
    env = robot_env(serve(backend).port, safety=SafetyConfig(frame_timeout=0.5))
    env.reset(seed=0)
    backend.frame_age_s = 0.8
    with pytest.raises(RobotTimeoutError, match=r"frame for 'image' is 0.800 s old, over the 0.5 s limit"):
        env.step(action(0, 0, 0, 0, 0, 0, 0))
    assert backend.stops == 1


class ScriptedCapture:
    """Stands in for cv2.VideoCapture: a few BGR frames, then nothing (an unplugged camera)."""

    def __init__(self, frames):
        self.frames = list(frames)

    def isOpened(self):
        return True

    def read(self):
        time.sleep(0.002)
        return (True, self.frames.pop(0)) if self.frames else (False, None)

    def release(self):
        pass


class ManualClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_a_local_camera_gives_its_image_and_the_watchdog_checks_its_age(faulty_backend, serve, robot_env):
    backend, clock = faulty_backend(), ManualClock()
    frame = np.zeros((240, 320, 3), np.uint8)
    frame[..., 2] = 250  # red, in OpenCV's BGR order
    wrist = OpenCVCamera(0, WRIST_IMAGE_SIZE, capture_factory=lambda source: ScriptedCapture([frame]), clock=clock)
    env = robot_env(serve(backend).port, cameras={"wrist_image": wrist}, wrist_image_size=WRIST_IMAGE_SIZE)
    obs, _ = env.reset(seed=0)
    assert obs["wrist_image"].shape == (*WRIST_IMAGE_SIZE, 3) and obs["wrist_image"][0, 0].tolist() == [250, 0, 0]
    assert obs["image"].shape == (*IMAGE_SIZE, 3)  # the front camera still comes from the server
    clock.now += 0.3
    env.step(action(0, 0, 0, 0, 0, 0, 0))
    clock.now += 0.3  # the camera delivered nothing since: its frame is now 0.6 s old
    with pytest.raises(RobotTimeoutError, match=r"local camera frame for 'wrist_image' is 0.600 s old"):
        env.step(action(0, 0, 0, 0, 0, 0, 0))
    assert backend.stops == 1


def test_a_server_that_disconnects_mid_episode_raises_a_connection_error(faulty_backend, serve, robot_env):
    server = serve(faulty_backend())
    env = robot_env(server.port)
    env.reset(seed=0)
    env.step(action(0, 0, 0, 0, 0, 0, 0))
    server.close()
    started = time.monotonic()
    with pytest.raises(RobotConnectionError, match="closed the connection during step"):
        env.step(action(0, 0, 0, 0, 0, 0, 0))
    assert time.monotonic() - started < 1.0, "a lost server is reported at once, not after a hang"
    with pytest.raises(RobotError, match=r"call reset\(\)"):
        env.step(action(0, 0, 0, 0, 0, 0, 0))
    with pytest.raises(RobotConnectionError, match="cannot connect"):
        env.reset()  # reset reconnects, and says so when the server is gone


def test_the_human_is_asked_to_reset_when_the_backend_cannot(faulty_backend, serve, robot_env):
    prompts = []
    env = robot_env(serve(faulty_backend(can_reset=False)).port, reset_prompt=prompts.append)
    env.reset(seed=0)
    env.reset(seed=1)
    assert prompts == [RESET_PROMPT, RESET_PROMPT] == ["reset the scene, then press Enter"] * 2
    simulated = robot_env(serve(faulty_backend()).port, reset_prompt=prompts.append)
    simulated.reset(seed=0)
    assert len(prompts) == 2, "a backend that resets the scene itself needs no human"


def test_a_real_robot_gives_no_info_so_the_env_never_claims_success(bare_arm, serve, robot_env):
    env = robot_env(serve(bare_arm).port, max_episode_steps=3, reset_prompt=lambda message: None)
    obs, info = env.reset()
    assert info == {} and obs["image"].mean() == 100
    np.testing.assert_allclose(obs["proprio"][:3], HOME)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(action(1, 0, 0, 0, 0, 0, 1))
        assert (reward, terminated, info) == (0.0, False, {})
    assert truncated and obs["proprio"][6] == 1.0
    np.testing.assert_allclose(obs["proprio"][0], 0.03, atol=1e-6)


def test_success_in_info_gives_the_lab_env_reward_and_ends_the_episode(bare_arm, serve, robot_env):
    bare_arm.read_state = lambda: kf_robot.RobotState(bare_arm.pose, {"is_success": True, "stage": 4})
    env = robot_env(serve(bare_arm).port, reset_prompt=lambda message: None)
    env.reset()
    _, reward, terminated, _, info = env.step(action(0, 0, 0, 0, 0, 0, 0))
    assert (reward, terminated, info["stage"]) == (1.0, True, 4) and type(info["is_success"]) is np.bool_


def test_close_and_ctrl_c_send_stop_first(faulty_backend, serve, robot_env):
    backend = faulty_backend()

    class InterruptedCamera:  # Ctrl-C arrives while the env reads its cameras, mid-step
        size = WRIST_IMAGE_SIZE
        interrupt = False

        def read(self):
            if self.interrupt:
                raise KeyboardInterrupt
            return np.zeros((*WRIST_IMAGE_SIZE, 3), np.uint8), 0.0

        def close(self):
            pass

    camera = InterruptedCamera()
    env = robot_env(serve(backend).port, cameras={"wrist_image": camera})
    env.reset(seed=0)
    camera.interrupt = True
    with pytest.raises(KeyboardInterrupt):
        env.step(action(0, 0, 0, 0, 0, 0, 0))
    assert backend.stops == 1
    camera.interrupt = False
    env.reset(seed=0)
    stops = backend.stops
    env.close()
    assert backend.stops > stops and env.client is None
    env.close()  # twice is fine


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(task="tip_attachment"), "the server's tool is 'gripper' but task tip_attachment uses 'pipette'"),
        (dict(image_size=256), r"gives 48 x 64 images, but 256 x 256 was asked for"),
        (dict(safety=SafetyConfig(limits=MotionLimits(0.05, 0.1))), r"exceed the server's"),
        (dict(cameras={"top_image": None}), r"cameras may only give"),
    ],
)
def test_mismatched_configurations_are_refused_and_free_the_server(faulty_backend, serve, kwargs, message):
    server = serve(faulty_backend())
    with pytest.raises(ValueError, match=message):
        RobotEnv(port=server.port, **{"task": TASK, **kwargs})
    RobotEnv(port=server.port, task=TASK).close()  # the refused env did not keep the only client slot


def test_safety_config_validates():
    with pytest.raises(ValueError, match="SafetyConfig.workspace must be a kf_lab.Workspace"):
        SafetyConfig(workspace=((0, 0, 0), (1, 1, 1)))
    with pytest.raises(ValueError, match="SafetyConfig.response_timeout must be a positive number"):
        SafetyConfig(response_timeout=float("inf"))
