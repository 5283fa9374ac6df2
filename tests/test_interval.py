"""qmax.method.interval: the greedy action over an interval, on analytic Q functions.

Concave quadratics with the optimum inside the interval, at a bound and outside it, a constant
(ties), bimodal functions (the global peak; equal peaks), and the invariants: inside the bounds,
never below the grid's best, deterministic, one call per round. With the defaults (21 grid points,
4 rounds of 11) the measured action error on quadratics is at most 4e-5 of the interval.
"""

import pytest
import torch

from qmax.method.interval import GRID, POINTS, REFINE, greedy, spacing

LOW, HIGH = -2.0, 2.0  # the pendulum's torque
W = HIGH - LOW


def centres(n: int, low: float, high: float, seed: int = 0) -> torch.Tensor:
    """(n, 1) float64 states, each the optimum ``c`` of its Q function, uniform in [low, high]."""
    g = torch.Generator().manual_seed(seed)
    return low + (high - low) * torch.rand((n, 1), generator=g, dtype=torch.float64)


def quadratic(curvature: float = 3.0):
    """``Q(s, a) = 5 - curvature (a - s)^2``: its maximum over the reals at ``a = s``."""
    return lambda s, a: 5.0 - curvature * (a - s) ** 2


def test_quadratic_optimum_inside_is_found_to_the_stated_accuracy():
    s = centres(20_000, LOW, HIGH)
    a, v = greedy(quadratic(), s, LOW, HIGH)
    err = (a - s[:, 0]).abs()
    h = spacing(LOW, HIGH)
    print(
        f"interior optimum: max |a - a*| = {float(err.max()):.3e} = {float(err.max()) / W:.2e} W "
        f"(last spacing {h / W:.1e} W), max value gap {float((5.0 - v).max()):.2e}"
    )
    assert h == pytest.approx(8e-5 * W)
    assert float(err.max()) <= h / 2 + 1e-12  # the nearest point of the last round
    assert float(err.max()) > h / 4  # and that is what it is, not better by luck
    torch.testing.assert_close(v, quadratic()(s, a[:, None])[:, 0], rtol=0, atol=0)
    assert float((5.0 - v).max()) <= 3.0 * (h / 2) ** 2 + 1e-12


@pytest.mark.parametrize("refine", [0, 1, 2, 3, 5])
def test_accuracy_shrinks_by_the_stated_factor_per_round(refine):
    s = centres(5000, LOW, HIGH, seed=1)
    a, _ = greedy(quadratic(), s, LOW, HIGH, refine=refine)
    err = float((a - s[:, 0]).abs().max())
    assert err <= spacing(LOW, HIGH, refine=refine) / 2 + 1e-12


@pytest.mark.parametrize(
    ("c", "expected"),
    [(HIGH, HIGH), (LOW, LOW), (HIGH + 0.7, HIGH), (LOW - 3.0, LOW), (HIGH - 1e-6, None)],
)
def test_quadratic_optimum_at_or_beyond_a_bound(c, expected):
    s = torch.full((3, 1), c, dtype=torch.float64)
    a, v = greedy(quadratic(), s, LOW, HIGH)
    if expected is not None:  # the bound itself, exactly
        assert a.tolist() == [expected] * 3
        assert v.tolist() == [5.0 - 3.0 * (expected - c) ** 2] * 3
    else:  # just inside: within the accuracy, never beyond the bound
        assert float((a - c).abs().max()) <= spacing(LOW, HIGH) / 2 and bool((a <= HIGH).all())


def test_constant_q_ties_to_the_lowest_action():
    s = torch.zeros((4, 3), dtype=torch.float64)
    a, v = greedy(lambda s, a: torch.full_like(a, 1.5), s, LOW, HIGH)
    assert a.tolist() == [LOW] * 4 and v.tolist() == [1.5] * 4
    # a plateau from 0.1 up (between grid points): its lower edge, to the accuracy
    a, v = greedy(lambda s, a: (a >= 0.1).double(), s, LOW, HIGH)
    assert bool((a >= 0.1).all()) and float((a - 0.1).max()) <= spacing(LOW, HIGH)
    assert v.tolist() == [1.0] * 4 and len(set(a.tolist())) == 1


def bimodal(s, a, height=1.0, width=0.3):
    """Two Gaussian peaks: at -1 (height 1) and at s (height ``height``)."""
    return torch.exp(-(((a + 1) / width) ** 2)) + height * torch.exp(-(((a - s) / width) ** 2))


def test_bimodal_finds_the_global_peak():
    s = torch.tensor([[1.0], [0.8], [1.3]], dtype=torch.float64)
    a, v = greedy(lambda s, a: bimodal(s, a, height=1.2), s, LOW, HIGH)
    torch.testing.assert_close(a, s[:, 0], rtol=0, atol=spacing(LOW, HIGH))
    assert bool((v > 1.19).all())
    # the lower peak is higher: found there instead
    a, _ = greedy(lambda s, a: bimodal(s, a, height=0.8), s, LOW, HIGH)
    torch.testing.assert_close(a, torch.full((3,), -1.0, dtype=torch.float64), rtol=0, atol=1e-3)


def test_bimodal_equal_peaks_tie_to_the_lower():
    s = torch.tensor([[1.0]], dtype=torch.float64)  # peaks at -1 and 1 on grid points, equal
    a, v = greedy(lambda s, a: bimodal(s, a, height=1.0), s, LOW, HIGH)
    assert a.tolist() == [-1.0] and float(v) == float(bimodal(s, torch.tensor([[-1.0]])))


def test_invariants_bounds_grid_best_determinism_and_calls():
    g = torch.Generator().manual_seed(2)
    s = torch.randn((500, 2), generator=g, dtype=torch.float64)
    w = torch.randn((500, 4), generator=g, dtype=torch.float64)
    calls = []

    def q(states, actions):  # a wiggly function: many local maxima
        calls.append(actions.shape)
        assert states.shape == (500, 2)
        return sum(
            w[:, k : k + 1] * torch.sin((k + 1) * 3.0 * actions + states[:, :1]) for k in range(4)
        )

    a, v = greedy(q, s, LOW, HIGH)
    assert calls == [(500, GRID)] + [(500, POINTS)] * REFINE
    assert bool(((a >= LOW) & (a <= HIGH)).all())
    grid = torch.linspace(LOW, HIGH, GRID, dtype=torch.float64).expand(500, GRID)
    assert bool((v >= q(s, grid).max(1).values).all())  # never below the grid's best
    torch.testing.assert_close(v, q(s, a[:, None])[:, 0], rtol=0, atol=0)
    a2, v2 = greedy(q, s, LOW, HIGH)
    assert torch.equal(a, a2) and torch.equal(v, v2)
    # a wide interval and a float32 Q: the same rules
    a3, v3 = greedy(lambda s, a: quadratic()(s, a).float(), s[:, :1], -10.0, 30.0)
    assert a3.dtype == torch.float64 and v3.dtype == torch.float32
    assert bool(((a3 >= -10.0) & (a3 <= 30.0)).all())


def test_rejects_an_empty_interval_and_bad_sizes():
    s = torch.zeros((2, 1), dtype=torch.float64)
    with pytest.raises(ValueError, match="low < high"):
        greedy(quadratic(), s, 1.0, 1.0)
    with pytest.raises(ValueError, match="grid"):
        greedy(quadratic(), s, LOW, HIGH, points=2)
