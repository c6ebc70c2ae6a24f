"""Schedules of Sec. III-C and IV-D."""
import pytest

from hp_hr.schedules import beta_schedule, epsilon_schedule, linear, rnd_weight_schedule, tau_schedule


@pytest.mark.parametrize("frac,expected", [(0.0, 0.6), (0.65, 0.6), (0.825, 0.3), (1.0, 0.0)])
def test_beta_constant_then_linear_to_zero_over_last_35_percent(frac, expected):
    assert beta_schedule(0.6, frac * 1000, 1000) == pytest.approx(expected, abs=1e-12)


def test_beta_zero_stays_zero_and_never_negative():
    assert all(beta_schedule(0.0, t, 100) == 0.0 for t in range(0, 120, 7))
    assert beta_schedule(1.0, 150, 100) == 0.0


def test_epsilon_and_tau():
    assert epsilon_schedule(0) == 1.0
    assert epsilon_schedule(500_000) == pytest.approx(0.525)
    assert epsilon_schedule(2_000_000) == pytest.approx(0.05)
    assert tau_schedule(0, 100) == 1.0 and tau_schedule(100, 100) == 0.5 and tau_schedule(50, 100) == 0.75
    assert linear(2.0, 1.0, 5, 0) == 1.0


def test_rnd_weight_annealed_over_last_25_percent():
    assert rnd_weight_schedule(1.0, 750, 1000) == 1.0
    assert rnd_weight_schedule(1.0, 875, 1000) == pytest.approx(0.5)
    assert rnd_weight_schedule(1.0, 1000, 1000) == 0.0
