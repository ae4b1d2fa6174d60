"""Plain-Python twin of :func:`mcrl.envs._tabular.reachable_states` (the tests compare the two)."""

import numpy as np


def reachable_states_reference(offsets, next_state, terminated, initial_probs, n_actions) -> np.ndarray:
    """States reachable from the start distribution from which the episode has not yet ended: depth first, one
    outcome at a time."""
    n_states = len(initial_probs)
    seen = np.zeros(n_states, bool)
    frontier = list(np.flatnonzero(initial_probs > 0))
    seen[frontier] = True
    while frontier:
        s = frontier.pop()
        lo, hi = offsets[s * n_actions], offsets[(s + 1) * n_actions]
        for k in range(lo, hi):
            s2 = next_state[k]
            if not terminated[k] and not seen[s2]:
                seen[s2] = True
                frontier.append(s2)
    return np.flatnonzero(seen).astype(np.int64)
