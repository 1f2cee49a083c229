"""manyhands.filters: the one low-pass (its cutoff rule), trajectories, rotations, One-Euro, jump guard."""

from __future__ import annotations

import math

import numpy as np
import pytest

from manyhands.errors import UserError
from manyhands.filters import (
    JumpGuard,
    LowPassFilter,
    OneEuroFilter,
    RotationLowPass,
    filter_trajectory,
    lowpass_alpha,
)


def test_alpha_is_the_first_order_coefficient_of_the_paper_setting():
    # 5 Hz cutoff at 50 Hz: alpha = dt / (dt + 1 / (2 pi fc)).
    assert lowpass_alpha(5.0, dt=0.02) == pytest.approx(0.02 / (0.02 + 1 / (2 * math.pi * 5)))
    assert lowpass_alpha(None, dt=0.02) == 1.0  # "no filtering" is said explicitly


@pytest.mark.parametrize("cutoff", [0.0, -5.0, math.nan, math.inf, "5"])
def test_an_invalid_cutoff_is_refused_not_read_as_off(cutoff):
    with pytest.raises(UserError, match="cutoff"):
        lowpass_alpha(cutoff, dt=0.02)
    with pytest.raises(UserError):
        LowPassFilter(cutoff, dt=0.02)


def test_the_sample_spacing_is_keyword_only_and_checked():
    with pytest.raises(TypeError):
        LowPassFilter(5.0, 50.0)  # a rate in Hz passed by position cannot be taken for dt
    with pytest.raises(UserError, match="dt"):
        lowpass_alpha(5.0, dt=0.0)


def test_lowpass_passes_the_first_sample_then_smooths_and_keeps_the_rate():
    f = LowPassFilter(5.0, dt=0.02)
    np.testing.assert_array_equal(f(np.zeros(2)), 0.0)
    np.testing.assert_array_equal(f.rate, 0.0)
    y = f(np.ones(2))
    np.testing.assert_allclose(y, f.alpha)
    np.testing.assert_allclose(f.rate, f.alpha / 0.02)
    for _ in range(100):
        y = f(np.ones(2))
    np.testing.assert_allclose(y, 1.0, atol=1e-6)
    y[:] = 7.0  # the output is a copy: the state does not change with it
    assert f.value[0] != 7.0
    f.reset()
    np.testing.assert_array_equal(f(np.full(2, 3.0)), 3.0)


def test_no_filtering_follows_the_input_and_still_reports_the_rate():
    f = LowPassFilter(None, dt=0.02)
    f(np.zeros(3))
    np.testing.assert_array_equal(f(np.array([1.0, 2.0, -1.0])), [1.0, 2.0, -1.0])
    np.testing.assert_allclose(f.rate, np.array([1.0, 2.0, -1.0]) / 0.02)


def test_nan_entries_hold_and_a_nan_first_sample_is_refused():
    f = LowPassFilter(5.0, dt=0.02)
    f(np.zeros(3))
    f(np.ones(3))
    held = f(np.array([np.nan, 1.0, 1.0]))
    assert held[0] == pytest.approx(f.alpha) and held[1] > f.alpha
    assert f.rate[0] == 0.0 and f.rate[1] > 0.0
    with pytest.raises(UserError):
        LowPassFilter(5.0, dt=0.02)(np.array([np.nan]))


def test_trajectory_filter_equals_the_streaming_filter():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(30, 4))
    f = LowPassFilter(3.0, dt=0.025)
    np.testing.assert_array_equal(filter_trajectory(x, 3.0, dt=0.025), np.stack([f(row) for row in x]))
    with pytest.raises(UserError):
        filter_trajectory(x, 0.0, dt=0.025)


def test_rotation_lowpass_converges_and_holds_on_nan():
    f = RotationLowPass(5.0, dt=0.02)
    f(np.eye(3))
    target = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    first = f(target)
    angle = np.arccos(np.clip((np.trace(first) - 1) / 2, -1, 1))
    assert 0.2 < angle < 1.0
    for _ in range(60):
        out = f(target)
    assert np.allclose(out, target, atol=1e-3)
    assert np.allclose(f(np.full((3, 3), np.nan)), out)


def test_jump_guard():
    guard = JumpGuard(0.05, max_rejections=2)
    assert guard.accept(np.zeros(3))
    assert not guard.accept(np.array([0.2, 0, 0]))
    assert not guard.accept(np.array([0.2, 0, 0]))
    assert guard.accept(np.array([0.2, 0, 0]))  # it stayed there: it is real


def test_one_euro_filter_smooths_a_still_hand_and_follows_a_fast_one():
    rng = np.random.default_rng(7)
    f = OneEuroFilter(25.0, min_cutoff=1.0, beta=4.0)
    still = [f(rng.normal(0, 0.003, 3)) for _ in range(100)]
    assert np.std(still[20:]) < 0.45 * 0.003  # jitter cut (a fixed 1 Hz low-pass: 0.33)
    f.reset()
    t = np.arange(50) / 25.0
    moving = np.stack([f(np.array([0.5 * ti, 0, 0])) for ti in t])  # 0.5 m/s
    lag = 0.5 * t[-1] - moving[-1, 0]
    assert lag < 0.03  # a 1 Hz low-pass would lag 8 cm behind
