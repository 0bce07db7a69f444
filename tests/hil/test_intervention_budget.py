"""The budgeted simulated human: ``InterventionBudget`` kept by ``ScriptedIntervener``, never exceeded, also across a
resume; without a binding budget the rules act as they do alone (the assisted condition)."""

import random

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from kf_torchrl.hil import InterventionBudget, InterventionConfig, ScriptedIntervener

EXPERT = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # holds the tool closed


def step(stage: int, tool: float = -1.0) -> TensorDict:
    """One env step's tensordict; the default policy opens the tool the expert holds closed (the tool rule fires)."""
    action = torch.zeros(7)
    action[6] = tool
    return TensorDict(stage=torch.tensor([stage]), proprio=torch.zeros(7), action=action)


def intervener(config: InterventionConfig, budget: InterventionBudget | None, seed: int = 0) -> ScriptedIntervener:
    return ScriptedIntervener(lambda: EXPERT, config, seed=seed, budget=budget)


def test_a_human_who_would_always_take_over_drives_exactly_the_budget_then_is_cut():
    """Tool rule at patience 1 on a policy that always contradicts the expert: without a budget every step is the
    human's; with one, the first ``min(total_steps, until_step)`` are, and the takeover running then is cut."""
    config = InterventionConfig(takeover_steps=7, max_takeovers=1000, tool_patience=1)
    free = intervener(config, None)
    assert all(free(step(0)) is not None for _ in range(50))
    for total, until, expected in ((12, 30, 12), (40, 18, 18), (0, 30, 0), (12, None, 12)):
        budget = InterventionBudget(total, until)
        budgeted = intervener(config, budget)
        human = [budgeted(step(0)) is not None for _ in range(50)]
        assert human == [True] * expected + [False] * (50 - expected), (total, until)
        assert (budget.steps, budget.spent, budget.remaining) == (50, expected, 0)


@settings(max_examples=150, deadline=None)
@given(
    total=st.integers(0, 60),
    until=st.one_of(st.none(), st.integers(0, 200)),
    steps=st.integers(1, 200),
    takeover_steps=st.integers(1, 15),
    max_takeovers=st.integers(1, 20),
    stall_steps=st.integers(1, 4),
    tool_patience=st.integers(1, 3),
    probability=st.sampled_from([1.0, 0.5]),
    seed=st.integers(0, 2**16),
)
def test_the_budgeted_human_never_exceeds_its_budget(
    total, until, steps, takeover_steps, max_takeovers, stall_steps, tool_patience, probability, seed
):
    """Random rules, episodes, stage progress and resumes (a new intervener whose budget is restored from the
    counts so far, as a resumed run restores it from what it persisted): at no step is more than ``total`` spent,
    no human step falls at or after ``until``, and the budget counts exactly the steps the human drove."""
    config = InterventionConfig(
        stall_steps=stall_steps,
        stall_factor=1e-6,
        takeover_steps=takeover_steps,
        max_takeovers=max_takeovers,
        intervention_probability=probability,
        tool_patience=tool_patience,
    )
    rng = random.Random(seed)
    budget = InterventionBudget(total, until)
    human, stage, current = [], 0, intervener(config, budget, seed)
    for t in range(steps):
        if rng.random() < 0.05:  # the run resumes: a new intervener, a new episode, the budget from the counts
            budget = InterventionBudget(total, until)
            budget.restore(t, sum(human))
            current, stage = intervener(config, budget, seed + t), 0
        elif rng.random() < 0.05:  # a new episode
            current.reset()
            stage = 0
        stage += rng.random() < 0.1
        human.append(current(step(stage, tool=rng.choice([-1.0, 1.0]))) is not None)
        assert sum(human) <= total and (until is None or not any(human[until:]))
        assert (budget.steps, budget.spent) == (t + 1, sum(human))


@pytest.mark.parametrize("seed", range(5))
def test_a_budget_that_never_binds_changes_nothing(seed):
    """The same rules and RNG draws with and without an unbounded budget: the assisted condition's behaviour."""
    config = InterventionConfig(stall_steps=3, takeover_steps=4, intervention_probability=0.5, tool_patience=2)
    rng = random.Random(seed)
    steps = [step(t // 17, tool=rng.choice([-1.0, 1.0])) for t in range(300)]
    runs = []
    for budget in (None, InterventionBudget(10**9)):
        current = intervener(config, budget, seed)
        runs.append([current(td) is not None for td in steps])
        assert budget is None or budget.spent == sum(runs[-1])
    assert runs[0] == runs[1] and 0 < sum(runs[0]) < 300


def test_a_restored_budget_keeps_what_was_spent():
    """A resumed run's intervener, its budget restored to 10 human steps of 10: no takeover, however often the
    rules fire; restored to 6 of 10, it drives 4 more."""
    config = InterventionConfig(max_takeovers=1000, tool_patience=1)
    spent = intervener(config, InterventionBudget(10, 100, steps=40, spent=10))
    assert not any(spent(step(0)) is not None for _ in range(30))
    budget = InterventionBudget(10, 100)
    budget.restore(40, 6)
    resumed = intervener(config, budget)
    assert [resumed(step(0)) is not None for _ in range(30)] == [True] * 4 + [False] * 26
    assert (budget.steps, budget.spent) == (70, 10)


def test_the_budget_of_a_run_is_its_shares_rounded_down():
    assert InterventionBudget.share(24_000, 0.1, 0.5) == InterventionBudget(2400, 12_000)
    assert InterventionBudget.share(101, 0.1, 0.5) == InterventionBudget(10, 50)
    assert InterventionBudget.share(100, 0.29).total_steps == 29  # not 28: 0.29 * 100 is 28.999999999999996
    assert InterventionBudget(5, 3, steps=1, spent=1).remaining == 2  # until_step binds first


@pytest.mark.parametrize(
    "bad",
    [
        {"total_steps": -1},
        {"total_steps": 2.5},
        {"total_steps": True},
        {"total_steps": 5, "until_step": -1},
        {"total_steps": 5, "steps": 2, "spent": 3},
    ],
)
def test_budget_validation(bad):
    with pytest.raises(ValueError):
        InterventionBudget(**bad)


def test_budget_misuse_is_refused():
    budget = InterventionBudget(1)
    budget.advance(human=True)
    with pytest.raises(RuntimeError, match="no human step left"):
        budget.advance(human=True)
    with pytest.raises(ValueError, match="spent"):
        budget.restore(3, 4)
    with pytest.raises(ValueError, match="shares"):
        InterventionBudget.share(100, 1.5)
    with pytest.raises(TypeError, match="InterventionBudget"):
        ScriptedIntervener(lambda: EXPERT, budget=10)
