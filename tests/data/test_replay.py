import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.checkpoint import Checkpoint, CheckpointError, StateDictCheckpointAdapter

from kf_torchrl.data import DemoOnlineReplay, ExtendCounts

DEMO = 1000  # demo rows carry markers >= DEMO, online rows markers below it


def rows(start, n, intervened=None, flag_shape=None):
    """``n`` transitions whose ``marker`` entry is ``start, start + 1, ...``, to tell every row apart."""
    td = TensorDict(
        {"marker": torch.arange(start, start + n), "obs": torch.randn(n, 3), "next": {"obs": torch.randn(n, 3)}}, [n]
    )
    if intervened is not None:
        flag = torch.as_tensor(intervened, dtype=torch.bool).expand(n).clone()
        td["intervened"] = flag.reshape(flag_shape or (n,))
    return td


def stored(buffer):
    """Markers of a TorchRL buffer's rows, in storage order."""
    return buffer[:]["marker"].tolist() if len(buffer) else []


def filled(demo_capacity=50, online_capacity=40, **kwargs):
    replay = DemoOnlineReplay(demo_capacity, online_capacity, **kwargs)
    replay.add_demos(rows(DEMO, 20, intervened=True))
    replay.extend(rows(0, 30, intervened=torch.arange(30) % 7 == 0))
    return replay


@pytest.mark.parametrize(
    "fraction, batch_size, n_demo", [(0.5, 256, 128), (0.25, 256, 64), (1.0, 32, 32), (0.0, 32, 0), (0.5, 7, 4)]
)
def test_sample_mixes_exact_proportions_demo_rows_first(fraction, batch_size, n_demo):
    replay = DemoOnlineReplay(50, 40, demo_fraction=fraction)
    replay.add_demos(rows(DEMO, 20))
    replay.extend(rows(0, 30))
    torch.manual_seed(0)
    batch = replay.sample(batch_size)
    assert batch.batch_size == (batch_size,)
    from_demo = batch["from_demo"]
    assert from_demo.dtype == torch.bool and from_demo.shape == (batch_size,)
    assert from_demo.tolist() == [True] * n_demo + [False] * (batch_size - n_demo)
    assert ((batch["marker"] >= DEMO) == from_demo).all()


def test_one_empty_buffer_samples_the_other_and_both_empty_raise():
    replay = DemoOnlineReplay(10, 10, batch_size=16)
    with pytest.raises(RuntimeError, match="empty"):
        replay.sample()
    replay.add_demos(rows(DEMO, 3))
    batch = replay.sample()
    assert batch["from_demo"].all() and (batch["marker"] >= DEMO).all() and batch.batch_size == (16,)

    online_only = DemoOnlineReplay(10, 10, demo_fraction=1.0)
    online_only.extend(rows(0, 3))
    batch = online_only.sample(8)
    assert not batch["from_demo"].any() and (batch["marker"] < DEMO).all()
    with pytest.raises(ValueError, match="batch_size"):
        online_only.sample()
    with pytest.raises(ValueError, match="batch_size"):
        online_only.sample(0)


@pytest.mark.parametrize("flag_shape", [None, (8, 1)])
def test_intervened_rows_go_to_demo_and_online(flag_shape):
    replay = DemoOnlineReplay(10, 20)
    intervened = torch.tensor([0, 1, 1, 0, 0, 0, 1, 0], dtype=torch.bool)
    counts = replay.extend(rows(0, 8, intervened=intervened, flag_shape=flag_shape))
    assert counts == ExtendCounts(online=8, demo=3)
    assert stored(replay._demo) == [1, 2, 6] and stored(replay._online) == list(range(8))
    assert (len(replay), replay.num_demo, replay.num_online) == (11, 3, 8)
    assert replay._demo[:]["intervened"].all(), "the flag is stored, not dropped"


def test_intervened_rows_stay_out_of_online_when_disabled():
    replay = DemoOnlineReplay(10, 20, interventions_to_online=False)
    counts = replay.extend(rows(0, 8, intervened=torch.tensor([0, 1, 1, 0, 0, 0, 1, 0], dtype=torch.bool)))
    assert counts == ExtendCounts(online=5, demo=3)
    assert stored(replay._demo) == [1, 2, 6] and stored(replay._online) == [0, 3, 4, 5, 7]


def test_data_without_the_key_is_all_online_and_a_non_bool_flag_is_refused():
    replay = DemoOnlineReplay(10, 20)
    assert replay.extend(rows(0, 4)) == ExtendCounts(online=4, demo=0) and replay.num_demo == 0
    bad = rows(0, 4)
    bad["intervened"] = torch.ones(4)
    with pytest.raises(TypeError, match="bool"):
        DemoOnlineReplay(10, 20).extend(bad)


def test_batched_collector_data_is_flattened_row_major():
    replay = DemoOnlineReplay(10, 20)
    collected = rows(0, 12, intervened=False).reshape(3, 4)  # [n_envs, T]
    collected["intervened"][1, 2] = True
    assert replay.extend(collected) == ExtendCounts(online=12, demo=1)
    assert stored(replay._online) == list(range(12)) and stored(replay._demo) == [6]
    assert "index" not in collected.keys(), "the caller's data is left as it was"


def test_demo_overflow_raises_and_writes_nothing():
    replay = DemoOnlineReplay(5, 20)
    replay.add_demos(rows(DEMO, 4, intervened=True))
    with pytest.raises(ValueError, match="demo_capacity=5"):
        replay.add_demos(rows(DEMO + 4, 2, intervened=True))
    with pytest.raises(ValueError, match="demo_capacity=5"):
        replay.extend(rows(0, 6, intervened=torch.tensor([1, 0, 1, 0, 0, 0], dtype=torch.bool)))
    assert stored(replay._demo) == [DEMO, DEMO + 1, DEMO + 2, DEMO + 3] and replay.num_online == 0
    replay.add_demos(rows(DEMO + 4, 1, intervened=True))
    assert replay.num_demo == 5


def test_online_overflow_overwrites_oldest_first():
    replay = DemoOnlineReplay(5, 5)
    replay.extend(rows(0, 3))
    replay.extend(rows(3, 4))
    assert stored(replay._online) == [5, 6, 2, 3, 4] and replay.num_online == 5
    replay.extend(rows(7, 12))  # more rows than the capacity in one write: row k lands at k % 5
    assert stored(replay._online) == [15, 16, 17, 18, 14] and replay._online.writer._cursor == 19 % 5


def test_rows_that_do_not_match_the_stored_ones_are_refused():
    replay = DemoOnlineReplay(10, 10)
    replay.add_demos(rows(DEMO, 3))
    with pytest.raises(ValueError, match="unexpected \\['intervened'\\]"):
        replay.extend(rows(0, 2, intervened=False))
    with pytest.raises(ValueError, match="missing \\['obs'\\]"):
        replay.extend(rows(0, 2).exclude("obs"))
    changed = rows(0, 2)
    changed["obs"] = changed["obs"].double()
    with pytest.raises(ValueError, match="changed"):
        replay.extend(changed)
    with pytest.raises(ValueError, match="reserved"):
        replay.extend(replay.sample(2).exclude("index"))
    with pytest.raises(ValueError, match="flat"):
        replay.add_demos(rows(DEMO, 4).reshape(2, 2))
    assert (replay.num_demo, replay.num_online) == (3, 0)


def assert_same(a, b):
    assert (a.num_demo, a.num_online) == (b.num_demo, b.num_online)
    for name in ("_demo", "_online"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.writer._cursor == y.writer._cursor
        if len(x):
            assert (x[:] == y[:]).all(), name


@pytest.mark.parametrize("container", ["directory", "archive"])
def test_checkpoint_round_trip_is_exact_and_continues_identically(tmp_path, container):
    original = filled(online_capacity=24)  # 30 online rows: already wrapped, cursor at 6
    Checkpoint(replay=original).save(tmp_path / "ckpt", format=container)
    restored = DemoOnlineReplay(50, 24)
    restored.add_demos(rows(DEMO, 2, intervened=True))  # whatever it held is replaced
    result = Checkpoint(replay=restored).load(tmp_path / "ckpt")
    assert result.loaded == {"replay"} and not result.incompatible
    assert_same(original, restored)
    assert restored._online.writer._cursor == 6

    more = rows(100, 9, intervened=torch.arange(9) == 4)
    for replay in (original, restored):
        replay.extend(more)
    assert_same(original, restored)
    torch.manual_seed(3)
    expected = original.sample(64)
    torch.manual_seed(3)
    assert (restored.sample(64) == expected).all()


def test_state_dict_round_trip_through_checkpoint(tmp_path):
    original = filled(online_capacity=24)
    Checkpoint().register("replay", original, adapter=StateDictCheckpointAdapter()).save(tmp_path / "ckpt")
    restored = DemoOnlineReplay(50, 24)
    Checkpoint().register("replay", restored, adapter=StateDictCheckpointAdapter()).load(tmp_path / "ckpt")
    assert_same(original, restored)
    torch.manual_seed(1)
    expected = original.sample(32)
    torch.manual_seed(1)
    assert (restored.sample(32) == expected).all()


def test_dumps_with_an_empty_buffer_round_trips(tmp_path):
    demo_only = DemoOnlineReplay(10, 10)
    demo_only.add_demos(rows(DEMO, 3))
    demo_only.dumps(tmp_path / "replay")
    restored = DemoOnlineReplay(10, 10)
    restored.extend(rows(0, 2))
    restored.loads(tmp_path / "replay")
    assert (restored.num_demo, restored.num_online) == (3, 0) and stored(restored._demo) == stored(demo_only._demo)
    restored.load_state_dict(DemoOnlineReplay(10, 10).state_dict())
    assert len(restored) == 0


def test_loading_into_other_capacities_raises_and_leaves_the_replay_unchanged(tmp_path):
    filled().dumps(tmp_path / "replay")
    other = DemoOnlineReplay(50, 41)
    other.extend(rows(0, 2))
    with pytest.raises(ValueError, match="online_capacity=40 but this replay has online_capacity=41"):
        other.loads(tmp_path / "replay")
    with pytest.raises(CheckpointError, match="online_capacity"):
        Checkpoint(replay=other).load(_checkpoint(tmp_path, filled()))
    with pytest.raises(ValueError, match="demo_capacity=50 but this replay has demo_capacity=49"):
        DemoOnlineReplay(49, 40).load_state_dict(filled().state_dict())
    assert (other.num_demo, other.num_online) == (0, 2) and stored(other._online) == [0, 1]
    with pytest.raises(ValueError, match="no complete"):
        other.loads(tmp_path / "nothing")


def _checkpoint(tmp_path, replay):
    return Checkpoint(replay=replay).save(tmp_path / "ckpt")


@pytest.mark.parametrize(
    "kwargs",
    [
        {"demo_fraction": -0.1},
        {"demo_fraction": 1.5},
        {"demo_fraction": math.nan},
        {"demo_capacity": 0},
        {"online_capacity": 0},
        {"online_capacity": 2.5},
        {"demo_capacity": True},
        {"batch_size": 0},
    ],
)
def test_bad_arguments_are_refused(kwargs):
    arguments = {"demo_capacity": 10, "online_capacity": 10} | kwargs
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        DemoOnlineReplay(**arguments)
