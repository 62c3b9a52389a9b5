"""The intervals' check along each parameter's profile (identify.uncertainty.check_profiles) on
small least-squares problems whose cost is known in closed form: a bowl passes; a cost flat
on one side of a parameter flags it, names the side and opens that side of its interval."""

import numpy as np

from identify.uncertainty import check_profiles, gauss_newton_uncertainty

rng = np.random.default_rng(0)
# Two parameters (log space) and three "states", 200 rows of a well-conditioned Jacobian.
J = rng.normal(size=(200, 5)) * 50.0
# The residual at the optimum: noise with its component along J's columns fitted away.
noise = rng.normal(size=200)
r0 = noise - J @ np.linalg.lstsq(J, noise, rcond=None)[0]


def _uncertainty():
    return gauss_newton_uncertainty(J, r0, 2, ("a", "b"), np.array([2.0, 0.5]), True)


def test_a_quadratic_cost_keeps_every_interval():
    unc = _uncertainty()
    assert unc.identifiable.all()

    def cost(delta):  # the linear model's own cost: exactly the bowl the intervals assume
        r = r0 + J @ delta
        return float(r @ r)

    checked = check_profiles(unc, J, r0, cost)
    assert checked.identifiable.all()
    np.testing.assert_array_equal(checked.ci95, unc.ci95)
    assert checked.statements == unc.statements


def test_a_fit_stopped_short_of_its_minimum_is_not_called_flat():
    """At a point where the gradient does not vanish the cost falls to one side and rises
    faster to the other; that is the optimiser's business (`converged`), and the curvature,
    which the intervals rest on, is still the bowl's."""
    column = np.linalg.pinv(J.T @ J)[:, 1]
    std_b = np.sqrt(column[1])
    # 1.5 std of b short of the minimum.
    short = r0 + J @ (np.eye(5)[1] * 1.5 * std_b)
    unc = gauss_newton_uncertainty(J, short, 2, ("a", "b"), np.array([2.0, 0.5]), True)

    def cost(delta):
        r = short + J @ delta
        return float(r @ r)

    # Along b's profile path, 2 std either way, the cost changes by -2 and +10 (the bowl's 4
    # tilted by 6): without the gradient's share the side below would look flat.
    path = column / column[1] * 2.0 * np.sqrt(unc.scale) * std_b
    tilted = [cost(s * path) - cost(np.zeros(5)) for s in (-1, 1)]
    assert tilted[0] < 0 < 4.0 * unc.scale < tilted[1], tilted
    checked = check_profiles(unc, J, short, cost)
    assert checked.identifiable.all(), checked.statements


def _flat_cost(side: float):
    """The linear model's cost with b's column acting only for steps of b against `side`
    (+1: flat above the estimate, as a tyre force below saturation does not depend on mu)."""

    def cost(delta):
        d = delta.copy()
        d[1] = min(d[1] * side, 0.0) * side
        r = r0 + J @ d
        return float(r @ r)

    return cost


def test_a_cost_flat_on_one_side_flags_the_parameter_and_opens_that_side():
    unc = _uncertainty()
    checked = check_profiles(unc, J, r0, _flat_cost(+1.0))
    assert list(checked.identifiable) == [True, False]
    assert np.isinf(checked.ci95[1, 1]) and checked.ci95[1, 0] == unc.ci95[1, 0]
    np.testing.assert_array_equal(checked.ci95[0], unc.ci95[0])
    assert checked.statements[-1].startswith("b: not identifiable")
    assert checked.statements[-1].endswith("do not bound it above"), checked.statements

    # Flat below instead: the lower bound opens to 0 (a physical parameter stays positive).
    below = check_profiles(unc, J, r0, _flat_cost(-1.0))
    assert below.ci95[1, 0] == 0.0 and below.ci95[1, 1] == unc.ci95[1, 1]
    assert below.statements[-1].endswith("do not bound it below")
