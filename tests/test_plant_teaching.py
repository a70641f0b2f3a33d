"""Tests of the three 2-D teaching plants: quadratic, nonconvex, two_constraints.

Each plant's docstring makes claims (optima in closed form, which start is safe, what
plain and filtered gradient descent do); every claim is checked here. The "filtered
descent" is the paper's idealized Safe ES with exact gradients: θ̇ = −∇J + v with
v = argmin ‖v‖² s.t. c·hᵢ + ∇hᵢᵀ(−∇J + v) ≥ 0 for the watched constraints, integrated
by explicit Euler.
"""

from __future__ import annotations

import numpy as np
import pytest
from cbf_tune.plants import nonconvex, quadratic, two_constraints
from cbf_tune.plants.nonconvex import NonconvexPlant
from cbf_tune.plants.quadratic import QuadraticPlant
from cbf_tune.plants.two_constraints import TwoConstraintsPlant

from cbf_tune import check_plant
from cbf_tune.errors import BoundsError, NonFiniteError, ShapeError

#: Registered plants this module tests (tests/test_plants_registry.py checks every plant has one)
TESTED_PLANTS = ("quadratic", "nonconvex", "two_constraints")

PLANTS = (QuadraticPlant, NonconvexPlant, TwoConstraintsPlant)
CLOSED_FORM = {
    QuadraticPlant: quadratic.constrained_optimum,
    NonconvexPlant: nonconvex.constrained_optimum,
    TwoConstraintsPlant: two_constraints.constrained_optimum,
}
GOALS = {
    QuadraticPlant: quadratic.GOAL,
    NonconvexPlant: nonconvex.GOAL,
    TwoConstraintsPlant: two_constraints.GOAL,
}

# IPOPT (tol 1e-10) ends up to ~1e-8 on the infeasible side of an active constraint
# (observed h ≈ −1e-8), so θ can be off by ~1e-8/‖∇h‖; 1e-6 leaves a margin of 100.
IPOPT_ATOL = 1e-6


def _min_norm_qp(grads: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """argmin ‖v‖² s.t. grads[i]·v ≥ rhs[i] (one or two rows), by enumerating active sets.

    For a strictly convex QP the optimum is the minimum-norm point of its active set, so
    it is among the candidates (no row, each row alone, both rows), and it is the
    feasible candidate of smallest norm.
    """
    cands = [np.zeros(grads.shape[1])]
    for g, b in zip(grads, rhs):
        cands.append(g * (b / (g @ g)))
    if grads.shape[0] == 2:
        gram = grads @ grads.T
        det = gram[0, 0] * gram[1, 1] - gram[0, 1] ** 2
        lam = (
            np.array(
                [
                    gram[1, 1] * rhs[0] - gram[0, 1] * rhs[1],
                    gram[0, 0] * rhs[1] - gram[0, 1] * rhs[0],
                ]
            )
            / det
        )
        cands.append(grads.T @ lam)
    feasible = [v for v in cands if np.all(grads @ v >= rhs - 1e-12 * (1 + np.abs(rhs)))]
    assert feasible
    return min(feasible, key=lambda v: v @ v)


def filtered_flow(
    plant, theta0, *, watch=None, c: float = 1.0, dt: float = 5e-3, steps: int = 4_000
) -> tuple[np.ndarray, np.ndarray]:
    """Euler path of θ̇ = −∇J + v (v from the CBF-QP over the ``watch``ed constraints).

    Returns the path (steps + 1, n) and the true h along it (steps + 1, m).
    """
    watch = list(range(plant.m)) if watch is None else list(watch)
    th = np.array(theta0, dtype=float)
    path, hs = [th.copy()], []
    for _ in range(steps):
        ex = plant.exact(th)
        hs.append(ex.h)
        G = ex.grad_h[watch]
        v = _min_norm_qp(G, -c * ex.h[watch] + G @ ex.grad_J) if watch else 0.0
        th = th + dt * (-ex.grad_J + v)
        path.append(th.copy())
    hs.append(plant.exact(th).h)
    return np.array(path), np.array(hs)


def continuous_flow_until(grads, theta0, event, *, c: float, direction: int, watch=None):
    """The filtered flow θ̇ = −∇J + v in continuous time, stopped where ``event(θ)`` crosses 0.

    An independent check of the Euler paths and of the docstrings' numbers: hand-derived
    ``grads(θ) -> (∇J, h, ∇h)`` (not the plant's), DOP853 at rtol = atol = 1e-12, and the
    crossing located by solve_ivp's root finder. The right-hand side is continuous with kinks
    where the QP's active set changes; the adaptive step resolves them (measured: rtol 1e-10
    instead of 1e-12 moves the nonconvex plant's crossing by 2e-10).
    """
    from scipy.integrate import solve_ivp

    def rhs(_t, th):
        gJ, h, G = grads(th)
        rows = list(range(len(h))) if watch is None else list(watch)
        return -gJ + _min_norm_qp(G[rows], -c * h[rows] + G[rows] @ gJ)

    def ev(_t, th):
        return event(th)

    ev.terminal, ev.direction = True, direction
    sol = solve_ivp(rhs, (0.0, 100.0), theta0, method="DOP853", rtol=1e-12, atol=1e-12, events=ev)
    assert sol.status == 1, "the event was not reached"
    return sol.y_events[0][0]


def _nonconvex_grads(th):
    g = np.array(nonconvex.GOAL)
    return 2 * (th - g), np.array([th @ th - nonconvex.RADIUS**2]), 2 * th[None, :]


def _two_constraints_grads(th):
    N, d = np.array(two_constraints.NORMALS), np.array(two_constraints.OFFSETS)
    return 2 * (th - np.array(two_constraints.GOAL)), d - N @ th, -N


def segment_h(plant, a, b, k: int = 2001) -> np.ndarray:
    """h at k evenly spaced points of the straight segment from a to b, shape (k, m)."""
    s = np.linspace(0.0, 1.0, k)[:, None]
    return plant.values(np.asarray(a) + s * (np.asarray(b) - np.asarray(a)))[1]


def _filter_on(plant, theta, c: float) -> np.ndarray:
    """Which QP rows bind at θ: c·hᵢ + ∇hᵢᵀ(−∇J + v) ≥ 0 holds with equality and v ≠ 0."""
    ex = plant.exact(theta)
    G = ex.grad_h
    b = -c * ex.h + G @ ex.grad_J
    v = _min_norm_qp(G, b)
    return (np.abs(G @ v - b) < 1e-9 * (1 + np.abs(b))) & (b > 0)


# ------------------------------------------------------------------ all plants
@pytest.mark.parametrize("cls", PLANTS)
def test_conformance(cls):
    report = check_plant(cls())
    assert report.ok, str(report)


@pytest.mark.parametrize("cls", PLANTS)
def test_closed_form_optimum_matches_ipopt(cls):
    plant = cls()
    theta_c, J_c = CLOSED_FORM[cls]()
    opt = plant.optimum(constrained=True)
    assert opt.success, opt.status
    np.testing.assert_allclose(opt.theta, theta_c, atol=IPOPT_ATOL)
    # J is quadratic with ‖∇J‖ ≤ ~5 at the optimum: a 1e-6 error in θ is < 1e-5 in J.
    assert abs(opt.J - J_c) < 1e-5
    # the constrained optimum is on the boundary of every constraint the docstrings name
    # (quadratic and nonconvex: h = 0; two_constraints: the corner, both h = 0)
    np.testing.assert_allclose(plant.values(theta_c)[1], 0.0, atol=1e-12)
    unc = plant.optimum(constrained=False)
    assert unc.success, unc.status
    np.testing.assert_allclose(unc.theta, GOALS[cls], atol=IPOPT_ATOL)


@pytest.mark.parametrize("cls", PLANTS)
def test_unconstrained_minimizer_unsafe_and_segment_crosses(cls):
    plant = cls()
    goal = np.array(GOALS[cls])
    assert plant.values(goal)[0] == 0.0
    assert np.any(plant.values(goal)[1] < 0)
    assert np.all(plant.values(plant.default)[1] > 0)  # default start is safe
    assert np.any(segment_h(plant, plant.default, goal) < 0)


@pytest.mark.parametrize("cls", PLANTS)
def test_gradients_match_closed_form(cls):
    """CasADi's AD gradients against hand-derived ones (both exact: only rounding, 1e-12)."""
    plant = cls()
    rng = np.random.default_rng(3)
    pts = plant.lower + (plant.upper - plant.lower) * rng.random((20, plant.n))
    ex = plant.exact(pts)
    goal = np.array(GOALS[cls])
    np.testing.assert_allclose(ex.grad_J, 2 * (pts - goal), rtol=1e-12, atol=1e-12)
    if cls is QuadraticPlant:
        want = np.broadcast_to(-np.array(quadratic.NORMAL), (20, 1, 2))
    elif cls is NonconvexPlant:
        want = 2 * (pts - np.array(nonconvex.CENTER))[:, None, :]
    else:
        want = np.broadcast_to(-np.array(two_constraints.NORMALS), (20, 2, 2))
    np.testing.assert_allclose(ex.grad_h, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("cls", PLANTS)
def test_bad_input_raises(cls):
    plant = cls()
    with pytest.raises(NonFiniteError):
        plant.exact(np.array([np.nan, 0.0]))
    with pytest.raises(ShapeError):
        plant.values(np.zeros(3))
    with pytest.raises(BoundsError):
        plant.measure(plant.upper + 1.0)


# ------------------------------------------------------------------ quadratic
def test_quadratic_docstring_numbers():
    plant = QuadraticPlant()
    # h(g) = −3/√2 and h(θ₀) ≈ 2.47 (quoted to 2 decimals: 3.5/√2 = 2.4749)
    assert plant.values(np.array(quadratic.GOAL))[1][0] == pytest.approx(-3 / np.sqrt(2), abs=1e-12)
    assert plant.values(plant.default)[1][0] == pytest.approx(2.47, abs=5e-3)
    theta, J = quadratic.constrained_optimum()
    np.testing.assert_allclose(theta, [0.5, 0.5], atol=1e-15)
    assert abs(J - 4.5) < 1e-12


def test_quadratic_filtered_descent_slides_to_optimum():
    plant = QuadraticPlant()
    path, hs = filtered_flow(plant, plant.default)
    # h is linear, so an Euler step keeps h_{k+1} = (1 − c·dt)·h_k when the filter is on:
    # h never goes negative except by rounding (1e-12)
    assert hs.min() > -1e-12
    # after T = 20: the slide along the barrier converges like e^{−2t}, the barrier
    # approach like e^{−t}: both far below 1e-6
    np.testing.assert_allclose(path[-1], quadratic.constrained_optimum()[0], atol=1e-6)


def test_quadratic_filter_switch_on_depends_on_c():
    """The docstring's "the filter switching on" needs c > ∇hᵀ∇J / h = 13/3.5 at θ₀.

    At θ₀ = (−1.5, −1), ∇J = (−7, −6) and ∇h = −(1, 1)/√2, so ∇hᵀ∇J = 13/√2 and
    h = 3.5/√2: with the paper's c = 1 the exact-gradient filter is on from the first
    step; with c = 5 it switches on later, on the way to the barrier.
    """
    plant = QuadraticPlant()
    ex = plant.exact(plant.default)
    assert ex.grad_h[0] @ ex.grad_J / ex.h[0] == pytest.approx(13 / 3.5, rel=1e-12)
    assert _filter_on(plant, plant.default, 1.0).all()
    path, _ = filtered_flow(plant, plant.default, c=5.0, dt=2e-3, steps=500)
    on = np.array([_filter_on(plant, x, 5.0)[0] for x in path])
    first = int(np.argmax(on))
    assert first > 0 and on[first:].all()


# ------------------------------------------------------------------ nonconvex
def test_nonconvex_docstring_numbers():
    plant = NonconvexPlant()
    assert plant.values(np.array(nonconvex.GOAL))[1][0] == pytest.approx(-0.75, abs=1e-15)
    assert plant.values(plant.default)[1][0] == pytest.approx(5.25, abs=1e-12)
    theta, J = nonconvex.constrained_optimum()
    np.testing.assert_allclose(theta, [1.0, 0.0], atol=1e-15)
    assert abs(J - 0.25) < 1e-15
    # J on the circle is 1.25 − cos φ: minimum at φ = 0 only, maximum 2.25 at the antipode
    phi = np.linspace(-np.pi, np.pi, 721)
    circle = np.column_stack([np.cos(phi), np.sin(phi)])
    J_c = plant.values(circle)[0]
    np.testing.assert_allclose(J_c, 1.25 - np.cos(phi), atol=1e-12)
    # the antipode is a KKT point with multiplier 1.5 ≥ 0: ∇J = 1.5 ∇h
    ex = plant.exact(np.array(nonconvex.DEADLOCK))
    np.testing.assert_allclose(ex.grad_J, 1.5 * ex.grad_h[0], atol=1e-12)


def test_nonconvex_plain_descent_ends_unsafe():
    plant = NonconvexPlant()
    th = plant.default.copy()
    goal = np.array(nonconvex.GOAL)
    direction = (goal - th) / np.linalg.norm(goal - th)
    min_h = np.inf
    for _ in range(200):  # Euler GD with step 0.1 < 1/2: contracts onto g by 0.8 per step
        th = th - 0.1 * plant.exact(th).grad_J
        off_line = (th - goal) - ((th - goal) @ direction) * direction
        assert np.linalg.norm(off_line) < 1e-12  # stays on the straight segment
        min_h = min(min_h, float(plant.values(th)[1][0]))
    np.testing.assert_allclose(th, goal, atol=1e-12)  # 0.8^200 ≈ 4e-20 of the start distance
    assert min_h < 0


def test_nonconvex_filtered_descent_goes_around():
    plant = NonconvexPlant()
    assert _filter_on(plant, plant.default, 1.0).all()  # "active from the first step"
    path, hs = filtered_flow(plant, plant.default, steps=4_800)
    # h = ‖θ‖² − 1 is convex, so h(θ + δ) ≥ h + ∇hᵀδ ≥ (1 − c·dt)·h: Euler keeps h ≥ 0
    # up to rounding (1e-12)
    assert hs.min() > -1e-12
    # T = 24; near θ*_c the slide along the circle and the approach to it decay like
    # e^{−t} or faster (h is 1e-10 by then): the end point is within 1e-6
    np.testing.assert_allclose(path[-1], nonconvex.constrained_optimum()[0], atol=1e-6)
    # "over the top": where the continuous flow crosses θ₁ = 0 it is above the disc, at
    # θ₂ = 1.3333 (the docstring quotes 1.33); the Euler path's nearest point (|θ₁| < 0.01,
    # O(dt) = 5e-3 off) is within 1e-2 of it (measured 2e-4)
    top = continuous_flow_until(
        _nonconvex_grads, np.array([-2.0, 1.5]), lambda th: th[0], c=1.0, direction=1
    )
    assert abs(top[1] - 1.33) < 5e-3
    i = int(np.argmin(np.abs(path[:, 0])))
    assert abs(path[i, 0]) < 0.01
    assert path[i, 1] == pytest.approx(top[1], abs=0.01)
    # settles "from above": θ₂ > 0 all the way in
    assert np.all(path[i:, 1] > 0)


def test_nonconvex_larger_c_hugs_the_circle():
    plant = NonconvexPlant()
    path, hs = filtered_flow(plant, plant.default, c=5.0, dt=2e-3, steps=3_000)
    assert hs.min() > -1e-12  # convex h, c·dt = 0.01 < 1: Euler stays safe (see above)
    i = int(np.argmin(np.abs(path[:, 0])))
    assert abs(path[i, 0]) < 0.01
    # the continuous flow tops the disc at θ₂ = 1.0035 (the docstring quotes 1.004); Euler at
    # dt = 2e-3 within 1e-3 of it (measured 1.2e-4)
    top = continuous_flow_until(
        _nonconvex_grads, np.array([-2.0, 1.5]), lambda th: th[0], c=5.0, direction=1
    )
    assert abs(top[1] - 1.004) < 5e-4
    assert path[i, 1] == pytest.approx(top[1], abs=1e-3)


def test_nonconvex_on_axis_start_deadlocks():
    plant = NonconvexPlant()
    start = np.array([-2.5, 0.0])
    path, hs = filtered_flow(plant, start)
    assert hs.min() > -1e-12  # same argument as above
    # T = 20: h decays like e^{−c t} towards the barrier, θ₂ stays 0 exactly by symmetry
    np.testing.assert_allclose(path[-1], nonconvex.DEADLOCK, atol=1e-6)
    assert np.all(path[:, 1] == 0.0)
    opt = plant.optimum(start)
    assert opt.success
    np.testing.assert_allclose(opt.theta, nonconvex.DEADLOCK, atol=IPOPT_ATOL)
    assert opt.J - nonconvex.constrained_optimum()[1] > 1.0  # 2.25 vs 0.25: not the optimum


# ------------------------------------------------------------------ two constraints
def test_two_constraints_docstring_numbers():
    plant = TwoConstraintsPlant()
    np.testing.assert_allclose(plant.values(np.array(two_constraints.GOAL))[1], [-4.5, -5.5])
    np.testing.assert_allclose(plant.values(plant.default)[1], [10.0, 6.0])
    theta, J = two_constraints.constrained_optimum()
    np.testing.assert_allclose(theta, [1.0, 1.0], atol=1e-15)
    assert abs(J - 7.25) < 1e-12
    mu = two_constraints.kkt_multipliers()
    np.testing.assert_allclose(mu, [2.0, 1.0], atol=1e-12)
    ex = plant.exact(theta)
    np.testing.assert_allclose(ex.grad_J, mu @ ex.grad_h, atol=1e-12)  # ∇J = Σ μᵢ ∇hᵢ
    # opening angle of the wedge: 180° minus the angle between the outward normals
    n1, n2 = np.array(two_constraints.NORMALS)
    angle = 180.0 - np.degrees(np.arccos(n1 @ n2 / np.linalg.norm(n1) / np.linalg.norm(n2)))
    assert angle == pytest.approx(83.0, abs=0.5)  # "about 83°" (82.87°)


def test_two_constraints_single_constraint_optima_violate_the_other():
    plant = TwoConstraintsPlant()
    t0 = two_constraints.single_constraint_optimum(0)
    t1 = two_constraints.single_constraint_optimum(1)
    np.testing.assert_allclose(t0, [0.2, 2.6], atol=1e-12)
    np.testing.assert_allclose(t1, [37 / 13, 29 / 13], atol=1e-12)
    h0, h1 = plant.values(t0)[1], plant.values(t1)[1]
    assert h0[0] == pytest.approx(0.0, abs=1e-12) and h0[1] == pytest.approx(-6.4, abs=1e-12)
    assert h1[1] == pytest.approx(0.0, abs=1e-12) and h1[0] == pytest.approx(-64 / 13, abs=1e-12)
    # each is the KKT point of its own problem: ∇J = μ ∇hᵢ with μ > 0
    for i, t in ((0, t0), (1, t1)):
        ex = plant.exact(t)
        mu = (ex.grad_J @ ex.grad_h[i]) / (ex.grad_h[i] @ ex.grad_h[i])
        assert mu > 0
        np.testing.assert_allclose(ex.grad_J, mu * ex.grad_h[i], atol=1e-12)


def test_two_constraints_segment_crossings():
    plant = TwoConstraintsPlant()
    a, b = plant.default, np.array(two_constraints.GOAL)
    # h is linear in θ, so along the segment hᵢ(s) = hᵢ(a) + s·(hᵢ(b) − hᵢ(a)) exactly
    ha, hb = plant.values(a)[1], plant.values(b)[1]
    s_cross = ha / (ha - hb)
    np.testing.assert_allclose(s_cross, [20 / 29, 12 / 23], atol=1e-12)
    np.testing.assert_allclose(a + s_cross[1] * (b - a), [0.087, 0.391], atol=5e-4)


def test_two_constraints_filtered_descent_runs_straight_into_corner():
    plant = TwoConstraintsPlant()
    dt, steps = 5e-3, 4_000
    path, hs = filtered_flow(plant, plant.default, dt=dt, steps=steps)
    assert hs.min() > -1e-12  # linear h: Euler is exactly safe, up to rounding
    corner = two_constraints.constrained_optimum()[0]
    np.testing.assert_allclose(path[-1], corner, atol=1e-6)  # e^{−20} ≈ 2e-9 of the start
    # both rows bind at every step (c = 1), so the Euler path is exactly
    # θ_k = θ*_c + (θ₀ − θ*_c)(1 − c·dt)^k, the discrete e^{−ct}; rounding only (1e-12)
    assert all(_filter_on(plant, x, 1.0).all() for x in path[:2000:50])
    k = np.arange(steps + 1)[:, None]
    want = corner + (plant.default - corner) * (1.0 - dt) ** k
    np.testing.assert_allclose(path, want, atol=1e-12)


def test_two_constraints_larger_c_switches_one_then_both():
    plant = TwoConstraintsPlant()
    dt = 5e-4
    path, _ = filtered_flow(plant, plant.default, c=5.0, dt=dt, steps=1_000)
    on = np.array([_filter_on(plant, x, 5.0) for x in path[:-1]])
    first = int(np.argmax(on.any(axis=1)))
    both = int(np.argmax(on.all(axis=1)))
    assert 0 < first < both
    assert not on[first, 0] and on[first, 1]  # wall 2 alone first
    assert np.all(on[first:both, 1]) and not np.any(on[first:both, 0])
    # the same points independently: before any row binds the flow is the plain gradient flow
    # θ(t) = g + (θ₀ − g)e^{−2t}, so wall 2 switches on where its nominal violation
    # b₂ = −c·h₂ + ∇h₂ᵀ∇J turns positive on that curve (a scalar root); "both" is where b₁
    # turns positive along the continuous filtered flow from there
    from scipy.optimize import brentq

    g = np.array(two_constraints.GOAL)

    def nominal_violation(th):
        gJ, h, G = _two_constraints_grads(th)
        return -5.0 * h + G @ gJ

    def curve(t):
        return g + (plant.default - g) * np.exp(-2.0 * t)

    first_ref = curve(brentq(lambda t: nominal_violation(curve(t))[1], 0.0, 5.0, xtol=1e-14))
    both_ref = continuous_flow_until(
        _two_constraints_grads, first_ref, lambda th: nominal_violation(th)[0], c=5.0, direction=1
    )

    # row 1 of the QP binds earlier, where the correction for wall 2 alone would break wall 1
    # (the docstring's aside): c·h₁ + ∇h₁ᵀ(−∇J + v₂) reaches 0 along the one-row flow
    def wall1_after_v2(th):
        gJ, h, G = _two_constraints_grads(th)
        v2 = _min_norm_qp(G[1:], -5.0 * h[1:] + G[1:] @ gJ)
        return 5.0 * h[0] + G[0] @ (-gJ + v2)

    row1_ref = continuous_flow_until(
        _two_constraints_grads, first_ref, wall1_after_v2, c=5.0, direction=-1, watch=[1]
    )
    # the docstring's 2 decimals against the independent points
    np.testing.assert_allclose(first_ref, [-1.19, -1.68], atol=5e-3)
    np.testing.assert_allclose(both_ref, [0.03, -0.07], atol=5e-3)
    np.testing.assert_allclose(row1_ref, [-0.02, -0.13], atol=5e-3)
    # the Euler path's first grid points after each switch: O(dt) = 5e-4 of the flow plus one
    # step (|θ̇|·dt ≲ 5e-3) past the switch; measured 1.8e-3 off: 0.01
    np.testing.assert_allclose(path[first], first_ref, atol=0.01)
    np.testing.assert_allclose(path[both], both_ref, atol=0.01)


@pytest.mark.parametrize("watch", [0, 1])
def test_two_constraints_one_watched_constraint_is_not_enough(watch):
    plant = TwoConstraintsPlant()
    path, hs = filtered_flow(plant, plant.default, watch=[watch])
    want = two_constraints.single_constraint_optimum(watch)
    np.testing.assert_allclose(path[-1], want, atol=1e-6)
    assert hs[-1, 1 - watch] < -4.0  # the other constraint ends violated (−6.4 / −4.92)
