import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv
from torchrl.envs.utils import check_env_specs

from kf_torchrl.hil import Intervener, InterventionConfig, InterventionPolicy, ScriptedIntervener

EXPERT = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]


class StageEnv(EnvBase):
    """A 7-d point whose stage rises on each step with ``action[0] > 0.5``; episodes last 8 steps."""

    def __init__(self):
        super().__init__()
        self.observation_spec = Composite(proprio=Unbounded(shape=(7,)), stage=Unbounded(shape=(1,), dtype=torch.int64))
        self.action_spec = Bounded(-1.0, 1.0, shape=(7,))
        self.reward_spec = Unbounded(shape=(1,))

    def _observation(self, done: bool) -> TensorDict:
        done = torch.tensor([done])
        return TensorDict(proprio=self._position.clone(), stage=self._stage.clone(), done=done, terminated=done)

    def _reset(self, tensordict):
        self._t, self._position, self._stage = 0, torch.zeros(7), torch.zeros(1, dtype=torch.int64)
        return self._observation(False)

    def _step(self, tensordict):
        action = tensordict["action"]
        self._t += 1
        self._position += 0.01 * action
        self._stage += int(action[0] > 0.5)
        return self._observation(self._t >= 8).set("reward", torch.zeros(1))

    def _set_seed(self, seed):
        return seed


class EveryThird(Intervener):
    """Overrides steps 2, 5, 8, ... of an episode with an out-of-range action; logs calls and resets in order."""

    def __init__(self):
        self.log, self._t = [], 0

    def __call__(self, tensordict):
        self.log.append("call")
        self._t += 1
        return torch.full((7,), 3.0) if self._t % 3 == 0 else None

    def reset(self):
        self.log.append("reset")
        self._t = 0


class Fixed(Intervener):
    def __init__(self, action):
        self.action = action

    def __call__(self, tensordict):
        return self.action

    def reset(self):
        pass


def zero_policy():
    return TensorDictModule(lambda proprio: torch.zeros(proprio.shape), in_keys=["proprio"], out_keys=["action"])


def test_writes_the_executed_action_and_the_flag():
    policy = InterventionPolicy(zero_policy(), Fixed(torch.full((7,), 0.5)))
    td = policy(TensorDict(proprio=torch.ones(7)))
    assert td["action"].tolist() == [0.5] * 7
    assert td["intervened"].dtype == torch.bool and td["intervened"].tolist() == [True]
    assert policy.in_keys == ["proprio"] and policy.out_keys == ["action", "intervened"]


def test_no_intervention_keeps_the_policy_action():
    policy = InterventionPolicy(zero_policy(), Fixed(None), intervened_key="human")
    td = policy(TensorDict(proprio=torch.ones(7)))
    assert td["action"].tolist() == [0.0] * 7
    assert td["human"].tolist() == [False]


def test_resets_the_intervener_on_is_init_before_consulting_it():
    intervener = EveryThird()
    policy = InterventionPolicy(zero_policy(), intervener)
    policy(TensorDict(proprio=torch.ones(7), is_init=torch.tensor([True])))
    policy(TensorDict(proprio=torch.ones(7), is_init=torch.tensor([False])))
    policy(TensorDict(proprio=torch.ones(7)))
    assert intervener.log == ["reset", "call", "call", "call"]


def test_clips_the_human_action_to_the_bounds():
    high = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.5])
    td = TensorDict(proprio=torch.ones(7))
    both = InterventionPolicy(zero_policy(), Fixed([3.0, -3.0, 0, 0, 0, 0, 3.0]), low=-torch.ones(7), high=high)
    assert both(td.clone())["action"].tolist() == [1.0, -1.0, 0, 0, 0, 0, 0.5]
    low_only = InterventionPolicy(zero_policy(), Fixed([3.0, -3.0, 0, 0, 0, 0, 3.0]), low=-torch.ones(7))
    assert low_only(td.clone())["action"].tolist() == [3.0, -1.0, 0, 0, 0, 0, 3.0]
    unclipped = InterventionPolicy(zero_policy(), Fixed([3.0] * 7))
    assert unclipped(td.clone())["action"].tolist() == [3.0] * 7


def test_rejects_bad_human_actions_and_bad_construction():
    td = TensorDict(proprio=torch.ones(7))
    with pytest.raises(ValueError, match="shape"):
        InterventionPolicy(zero_policy(), Fixed(torch.zeros(6)))(td)
    with pytest.raises(ValueError, match="NaN or inf"):
        InterventionPolicy(zero_policy(), Fixed([float("nan")] + [0.0] * 6))(td)
    with pytest.raises(ValueError, match="action key"):
        InterventionPolicy(zero_policy(), Fixed(None), action_key="command")
    with pytest.raises(ValueError, match="must not exceed"):
        InterventionPolicy(zero_policy(), Fixed(None), low=torch.ones(7), high=torch.zeros(7))
    with pytest.raises(TypeError, match="Intervener"):
        InterventionPolicy(zero_policy(), lambda td: None)


def test_env_rollout_stores_the_executed_action_and_resets_per_episode():
    env = TransformedEnv(StageEnv(), InitTracker())
    check_env_specs(env, seed=0)
    intervener = EveryThird()
    policy = InterventionPolicy(
        zero_policy(), intervener, low=env.action_spec.space.low, high=env.action_spec.space.high
    )
    data = env.rollout(20, policy=policy, break_when_any_done=False)
    intervened = data["intervened"].squeeze(-1)
    # three episodes (8 + 8 + 4 steps), each overriding its steps 2 and 5
    expected = [t % 8 in (2, 5) for t in range(20)]
    assert data["intervened"].shape == (20, 1) and intervened.tolist() == expected
    assert (data["action"][intervened] == 1.0).all() and (data["action"][~intervened] == 0.0).all()
    assert intervener.log.count("reset") == 3


def test_scripted_expert_in_a_rollout_takes_over_after_a_stall_and_hands_back_on_progress():
    env = TransformedEnv(StageEnv(), InitTracker())
    config = InterventionConfig(stall_steps=3, takeover_steps=5, tool_tolerance=None)
    intervener = ScriptedIntervener(lambda: EXPERT, config, seed=0)
    data = env.rollout(16, policy=InterventionPolicy(zero_policy(), intervener), break_when_any_done=False)
    intervened = data["intervened"].squeeze(-1).tolist()
    # per 8-step episode: 3 stalled policy steps, one expert step that makes progress, 3 more, the expert again
    assert intervened == [False, False, False, True] * 4
    assert data["action"][data["intervened"].squeeze(-1)].tolist() == [EXPERT] * 4
    assert intervener.reasons == {"stall": 4}


def make_step(stage=0, position=(0.0, 0.0, 0.1), tool=0.0):
    action = torch.zeros(7)
    action[6] = tool
    return TensorDict(stage=torch.tensor([stage]), proprio=torch.tensor([*position, 0.0, 0.0, 0.0, 0.0]), action=action)


def pattern(intervener, steps):
    """True where the intervener took over, for a sequence of step tensordicts."""
    return [intervener(step) is not None for step in steps]


def scripted(seed=0, expert=EXPERT, **config):
    return ScriptedIntervener(lambda: expert, InterventionConfig(**{"tool_tolerance": None, **config}), seed=seed)


def test_stall_triggers_after_exactly_stall_steps_without_progress():
    intervener = scripted(stall_steps=4)
    assert pattern(intervener, [make_step()] * 5) == [False] * 4 + [True]
    assert intervener.takeovers == 1 and intervener.reasons == {"stall": 1}
    assert intervener(make_step()).tolist() == EXPERT


def test_stall_limit_of_each_stage_scales_with_the_experts_steps_in_it():
    # stage 0: the expert needs 10 steps, 1.5 x 10 = 15; stage 1: 2 steps, below the floor of stall_steps = 4
    config = InterventionConfig(stall_steps=4, stall_factor=1.5, tool_tolerance=None)
    intervener = ScriptedIntervener(lambda: EXPERT, config, seed=0, stage_steps=(10, 2))
    assert intervener.stall_limits == (15, 4)
    assert pattern(intervener, [make_step(0)] * 16) == [False] * 15 + [True]
    intervener.reset()
    assert pattern(intervener, [make_step(0)] + [make_step(1)] * 5) == [False] * 5 + [True]
    intervener.reset()  # stages past the last use the last limit
    assert pattern(intervener, [make_step(0)] + [make_step(5)] * 5) == [False] * 5 + [True]
    with pytest.raises(ValueError, match="stage index"):
        ScriptedIntervener(lambda: EXPERT, seed=0, stage_steps=(3,))(make_step(0.5))
    for bad in [(), (0, 3), (2.5,)]:
        with pytest.raises(ValueError, match="stage_steps"):
            ScriptedIntervener(lambda: EXPERT, seed=0, stage_steps=bad)


def test_takeover_length_is_bounded_and_the_stall_count_restarts_after_it():
    intervener = scripted(stall_steps=2, takeover_steps=3)
    assert pattern(intervener, [make_step()] * 8) == [False, False, True, True, True, False, False, True]
    assert intervener.intervened_steps == 4 and intervener.takeovers == 2


def test_takeover_ends_early_on_progress():
    intervener = scripted(stall_steps=2, takeover_steps=5)
    steps = [make_step(0)] * 4 + [make_step(1)] * 3
    assert pattern(intervener, steps) == [False, False, True, True, False, False, True]
    # a stage that drops and returns to its best is no progress
    intervener = scripted(stall_steps=2)
    assert pattern(intervener, [make_step(1), make_step(0), make_step(1)]) == [False, False, True]


def test_workspace_exit_triggers_an_unsafe_takeover():
    intervener = scripted(workspace_low=(-0.2, -0.2, 0.0), workspace_high=(0.2, 0.2, 0.3))
    inside, outside = make_step(position=(0.1, -0.1, 0.2)), make_step(position=(0.1, -0.1, 0.35))
    assert pattern(intervener, [inside, outside]) == [False, True]
    assert intervener.reasons == {"unsafe": 1}
    assert pattern(scripted(), [outside]) == [False]  # no box, no rule


def test_tool_disagreement_triggers_and_can_be_disabled():
    holding = [0.0] * 6 + [1.0]
    intervener = ScriptedIntervener(lambda: holding, InterventionConfig(tool_patience=1), seed=0)
    assert pattern(intervener, [make_step(tool=0.5), make_step(tool=-1.0)]) == [False, True]
    assert intervener.reasons == {"tool": 1}
    assert pattern(scripted(expert=holding), [make_step(tool=-1.0)]) == [False]


def test_tool_patience_needs_consecutive_disagreements():
    holding = [0.0] * 6 + [1.0]
    intervener = ScriptedIntervener(lambda: holding, InterventionConfig(tool_patience=3), seed=0)
    opens, holds = make_step(tool=-1.0), make_step(tool=1.0)
    # two opening steps, an agreeing one (the count restarts), then three in a row
    assert pattern(intervener, [opens, opens, holds, opens, opens, opens]) == [False] * 5 + [True]
    assert intervener.reasons == {"tool": 1}


def test_max_takeovers_caps_each_episode_and_reset_renews_it():
    intervener = scripted(stall_steps=1, takeover_steps=1, max_takeovers=2)
    assert sum(pattern(intervener, [make_step()] * 20)) == 2
    assert (intervener.takeovers, intervener.intervened_steps) == (2, 2)
    intervener.reset()
    assert (intervener.takeovers, intervener.intervened_steps) == (0, 0)
    assert sum(pattern(intervener, [make_step()] * 20)) == 2
    assert intervener.reasons == {"stall": 4}  # lifetime counts survive the reset


def test_intervention_probability_sets_the_rate_reproducibly():
    assert not any(pattern(scripted(stall_steps=1, intervention_probability=0.0), [make_step()] * 100))
    runs = [
        pattern(
            scripted(seed=3, stall_steps=1, takeover_steps=1, max_takeovers=100, intervention_probability=0.5),
            [make_step()] * 200,
        )
        for _ in range(2)
    ]
    assert runs[0] == runs[1]
    assert 0 < sum(runs[0]) < 100


def test_a_declined_trigger_gives_the_policy_another_stall_steps():
    class Draws:
        def __init__(self, *values):
            self.values = list(values)

        def random(self):
            return self.values.pop(0)

    intervener = scripted(stall_steps=2, intervention_probability=0.5)
    intervener._rng = Draws(0.9, 0.1)  # the first trigger is declined, the second accepted
    assert pattern(intervener, [make_step()] * 5) == [False, False, False, False, True]
    assert intervener.reasons == {"stall": 1}


def test_reasons_count_every_rule_over_the_lifetime():
    intervener = ScriptedIntervener(
        lambda: [0.0] * 6 + [1.0],
        InterventionConfig(
            stall_steps=2, takeover_steps=1, tool_patience=1, workspace_low=(-1, -1, -1), workspace_high=(1, 1, 1)
        ),
        seed=0,
    )
    intervener(make_step(position=(2.0, 0.0, 0.0)))
    intervener.reset()
    intervener(make_step(tool=-1.0))
    intervener.reset()
    pattern(intervener, [make_step(tool=1.0)] * 3)
    assert intervener.reasons == {"unsafe": 1, "tool": 1, "stall": 1}


@pytest.mark.parametrize(
    "bad",
    [
        {"stall_steps": 0},
        {"takeover_steps": 2.5},
        {"tool_patience": 0},
        {"stall_factor": 0.0},
        {"max_takeovers": True},
        {"intervention_probability": -0.1},
        {"intervention_probability": float("nan")},
        {"tool_tolerance": 0.0},
        {"tool_tolerance": float("inf")},
        {"workspace_low": (0, 0, 0)},
        {"workspace_low": (0, 0, 1), "workspace_high": (1, 1, 1)},
        {"workspace_low": (0, 0), "workspace_high": (1, 1, 1)},
    ],
)
def test_config_validation(bad):
    with pytest.raises(ValueError):
        InterventionConfig(**bad)


def test_scripted_intervener_rejects_bad_input():
    with pytest.raises(ValueError, match="batch size"):
        scripted()(TensorDict(stage=torch.zeros(2, 1), action=torch.zeros(2, 7), batch_size=[2]))
    with pytest.raises(KeyError, match="stage"):
        scripted()(TensorDict(action=torch.zeros(7)))
    with pytest.raises(ValueError, match="scalar"):
        scripted()(TensorDict(stage=torch.zeros(2), action=torch.zeros(7)))
    with pytest.raises(ValueError, match="expert"):
        ScriptedIntervener(lambda: [0.0] * 6)(make_step())
    with pytest.raises(TypeError, match="expert"):
        ScriptedIntervener([0.0] * 7)
