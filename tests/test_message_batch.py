"""One step's messages as a ``MessageBatch``: the sequence it was made of, its stacked arrays
equal to the messages' values, and the neighbour cull and the safety layer's gather giving
the same bits through them as message by message."""

from contextlib import contextmanager

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sims.scenario import load_scenario
from sqp_formation import messages as messages_module
from sqp_formation.messages import STACKED_FROM, MessageBatch, PlanMessage
from sqp_formation.neighbours import gather_neighbours
from sqp_formation.safety import SafetyLayer
from tests.test_messages import messages as random_messages


@contextmanager
def stacked_from(count: int):
    """Receivers read batches of ``count`` messages or more through the stacked arrays."""
    saved = messages_module.STACKED_FROM
    messages_module.STACKED_FROM = count
    try:
        yield
    finally:
        messages_module.STACKED_FROM = saved


def _crowd(seed: int, count: int, spread: float, mixed: bool) -> list:
    """``count`` plans sent at step 9 (full sharing, N = 20), positions within +-``spread``
    m, states of 3 and 2 columns in turn; with ``mixed``, every fifth sent at step 8 with
    every other index."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        late = mixed and i % 5 == 4
        indices = np.arange(0, 21, 2) if late else np.arange(21)
        states = np.zeros((indices.size, 3 - i % 2))
        states[:, :2] = rng.uniform(-spread, spread, 2) + rng.normal(0.0, 0.3, (indices.size, 2))
        out.append(PlanMessage(i, 8 if late else 9, 0.9, indices, states))
    return out


@settings(max_examples=60)
@given(st.lists(random_messages(), max_size=6))
def test_a_batch_is_the_sequence_it_was_made_of(received):
    batch = MessageBatch(received)
    assert isinstance(batch, tuple) and batch == tuple(received)
    assert all(batch[c] is m for c, m in enumerate(received))
    np.testing.assert_array_equal(batch.senders, [m.sender for m in received])
    assert batch.senders.dtype == np.int64
    expected = np.array([m.states[0, :2] for m in received]).reshape(-1, 2)
    np.testing.assert_array_equal(batch.positions, expected)
    same = len({(m.step, m.indices.tobytes()) for m in received}) <= 1
    assert batch.one_layout is same
    samples = batch.position_samples
    if received and same:
        np.testing.assert_array_equal(samples, np.array([m.states[:, :2] for m in received]))
    else:
        assert samples is None
    for array in (batch.senders, batch.positions, samples):
        if array is not None:
            assert not array.flags.writeable


@settings(max_examples=40, deadline=None)
@example(seed=0, count=STACKED_FROM, mixed=False, me=3, formation=[3, 5])  # I am in it
@given(
    seed=st.integers(0, 2**31),
    count=st.integers(STACKED_FROM, 60),
    mixed=st.booleans(),
    me=st.integers(0, 70),
    formation=st.lists(st.integers(0, 70), max_size=4),
)
def test_the_stacked_reads_give_the_bits_of_the_message_by_message_ones(
    seed, count, mixed, me, formation
):
    config = load_scenario("circle", robots=8).controller
    received = _crowd(seed, count, spread=3.0 * np.sqrt(count), mixed=mixed)
    batch = MessageBatch(received)
    mine = received[me] if me < count else None
    # where my own message says I am (its first sample), as in a closed loop
    position = mine.states[0] if mine is not None else np.array([0.3, -0.2, 0.0])
    always = {int(j): 1.0 for j in formation}
    results = []
    for threshold in (10**9, STACKED_FROM):  # message by message, then stacked
        with stacked_from(threshold):
            plans = gather_neighbours(
                config.avoidance, me, position, mine, batch, 10, 20, always=always
            )
            layer = SafetyLayer.from_config(config, me)
            results.append(((plans.ids, plans.positions, plans.valid), layer._gather(batch, 10)))
    (plans_a, gathered_a), (plans_b, gathered_b) = results
    for a, b in zip((*plans_a, *gathered_a), (*plans_b, *gathered_b), strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)  # bit for bit (NaN where no next sample)


def test_a_crowd_is_culled_and_gathered_through_the_stacked_arrays():
    """The stacked path is the one taken for a big batch (not only an equal result)."""
    config = load_scenario("circle", robots=8).controller
    batch = MessageBatch(_crowd(3, 40, spread=20.0, mixed=False))
    plans = gather_neighbours(config.avoidance, 0, np.zeros(3), None, batch, 10, 20)
    assert "positions" in vars(batch)  # read through the stacked positions
    assert 0 < plans.count < 40
    positions, margins, following, senders = SafetyLayer.from_config(config, 0)._gather(batch, 10)
    assert "position_samples" in vars(batch)
    np.testing.assert_array_equal(senders, np.arange(1, 40))
    np.testing.assert_array_equal(positions, [m.states[1, :2] for m in batch[1:]])
    np.testing.assert_array_equal(following, [m.states[2, :2] for m in batch[1:]])
    assert (margins == 0.0).all()


@pytest.mark.parametrize("count", [0, 1, 4])
def test_a_small_batch_is_read_message_by_message(count):
    config = load_scenario("circle", robots=8).controller
    batch = MessageBatch(_crowd(1, count, spread=1.0, mixed=False))
    gather_neighbours(config.avoidance, 0, np.zeros(3), None, batch, 10, 20)
    SafetyLayer.from_config(config, 0)._gather(batch, 10)
    assert "positions" not in vars(batch) and "position_samples" not in vars(batch)


def test_a_plain_list_is_read_message_by_message_and_gives_the_same():
    """Only a shared ``MessageBatch`` is read through stacked arrays; a list (one robot per
    process, as the runtime's agents receive them) is read as it always was."""
    config = load_scenario("circle", robots=8).controller
    received = _crowd(5, 40, spread=12.0, mixed=False)
    batch = MessageBatch(received)
    layer = SafetyLayer.from_config(config, 7)
    here = received[7].states[0]
    from_list = gather_neighbours(config.avoidance, 7, here, received[7], received, 10, 20)
    from_batch = gather_neighbours(config.avoidance, 7, here, received[7], batch, 10, 20)
    for a, b in zip(
        (from_list.ids, from_list.positions, *layer._gather(received, 10)),
        (from_batch.ids, from_batch.positions, *layer._gather(batch, 10)),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    assert "positions" in vars(batch) and "position_samples" in vars(batch)
