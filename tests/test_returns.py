import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mcrl.episodes._returns import (
    discounted_returns,
    discounted_returns_reference,
    first_visit_mask,
    first_visit_mask_reference,
)


def test_returns_by_hand():
    # two episodes: rewards (1, 2, 3) and (5); gamma 0.5: G = (1 + .5*2 + .25*3, 2 + .5*3, 3), (5)
    g = discounted_returns(np.array([1.0, 2.0, 3.0, 5.0]), np.array([0, 3, 4]), 0.5)
    np.testing.assert_allclose(g, [2.75, 3.5, 3.0, 5.0])


def test_first_visits_by_hand():
    mask = first_visit_mask(np.array([2, 1, 2, 2, 1]), np.array([0, 3, 5]), 3)
    assert mask.tolist() == [True, True, False, True, True]


episodes = st.lists(st.lists(st.tuples(st.integers(0, 4), st.floats(-10, 10)), min_size=1, max_size=12),
                    min_size=1, max_size=8)


@settings(max_examples=60, deadline=None)
@given(episodes, st.floats(0, 1))
def test_kernels_match_twins(data, gamma):
    keys = np.array([k for ep in data for k, _ in ep])
    rewards = np.array([r for ep in data for _, r in ep])
    offsets = np.concatenate([[0], np.cumsum([len(ep) for ep in data])])
    np.testing.assert_array_equal(first_visit_mask(keys, offsets, 5), first_visit_mask_reference(keys, offsets))
    np.testing.assert_allclose(discounted_returns(rewards, offsets, gamma),
                               discounted_returns_reference(rewards, offsets, gamma), rtol=1e-12, atol=1e-12)
