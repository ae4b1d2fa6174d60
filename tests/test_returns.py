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


def test_the_public_kernels_refuse_what_would_index_past_their_tables():
    """first_visit_mask indexed a table of n_keys by each key (an out-of-range key wrote past it); offsets past
    the rewards, and gamma 2, were taken."""
    import numpy as np
    import pytest

    from mcrl._core.errors import McrlInputError
    from mcrl.episodes._returns import discounted_returns, first_visit_mask

    with pytest.raises(McrlInputError, match=r"keys must be in \[0, 1\]"):
        first_visit_mask(np.array([5]), [0, 1], 2)
    with pytest.raises(McrlInputError, match="offsets must run from 0 to the 3 steps"):
        discounted_returns(np.ones(3), [0, 5])
    with pytest.raises(McrlInputError, match="gamma must be in"):
        discounted_returns(np.ones(3), [0, 3], gamma=2.0)
    assert discounted_returns(np.ones(3), [0, 3], 0.5).tolist() == [1.75, 1.5, 1.0]
