"""10,000 random-action steps on every (task, hand) pair: no exception, no NaN (slow; run with -m slow)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import SIM_HANDS as HANDS
from conftest import SIM_TASKS as TASKS
from conftest import make_sim_env as make


@pytest.mark.slow
@pytest.mark.parametrize("hand", HANDS)
@pytest.mark.parametrize("task", sorted(TASKS))
def test_ten_thousand_random_steps(task, hand):
    env = make(task, hand)
    env.reset(seed=7)
    env.action_space.seed(7)
    unstable = 0
    for t in range(10_000):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert np.all(np.isfinite(obs)) and np.isfinite(reward) and not terminated
        unstable += info["unstable"]
        if truncated or (t + 1) % env.horizon == 0:
            env.reset()
    # Instability is handled (truncation), but the scenes should not produce it under random actions.
    assert unstable == 0
