"""Scaled coordinates: transforms, identity bit for bit, a scaled run equals a re-united plant."""

import numpy as np
import pytest
from cbf_tune.comparisons.studies.steering import detuned_start
from cbf_tune.plants.steering import SteeringPlant
from hypothesis import given
from hypothesis import strategies as st

from cbf_tune import SafeES, default_params, make_plant, tune
from cbf_tune.core.fast_es import NewtonParams, NewtonSafeES
from cbf_tune.core.scaling import ScaledController, Scaling, scales_from_estimates
from cbf_tune.errors import ParameterError, ShapeError, UnknownOptionError

finite = st.floats(-10, 10, allow_nan=False)
pos = st.floats(0.01, 10)


@given(
    st.lists(finite, min_size=3, max_size=3),
    st.lists(pos, min_size=3, max_size=3),
    pos,
    st.lists(finite, min_size=3, max_size=3),
)
def test_roundtrips_and_chain_rule(ref, scale, js, theta):
    sc = Scaling(ref=ref, scale=scale, J_scale=js, h_scale=2.0)
    th = np.array(theta)
    # one multiply-add each way: back to θ within a few ulps of its magnitude
    np.testing.assert_allclose(sc.to_raw(sc.to_scaled(th)), th, rtol=1e-12, atol=1e-12)
    # J_u(u) = J(θ_ref + s⊙u)/σ_J for J(θ) = cᵀθ + ½θᵀAθ: ∇_u and ∇²_u by the chain rule
    c = np.array([0.3, -1.0, 2.0])
    A = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, -0.2], [0.0, -0.2, 4.0]])
    g = c + A @ th
    s = np.array(scale)
    np.testing.assert_allclose(sc.grad_J_to_scaled(g), s * g / js, rtol=1e-12)
    np.testing.assert_allclose(sc.hessian_to_scaled(A), np.outer(s, s) * A / js, rtol=1e-12)
    np.testing.assert_allclose(sc.grad_J_to_raw(sc.grad_J_to_scaled(g)), g, rtol=1e-12)
    np.testing.assert_allclose(sc.hessian_to_raw(sc.hessian_to_scaled(A)), A, rtol=1e-12)
    lo, hi = sc.bounds_to_scaled(th - 1, th + 1)
    assert (hi > lo).all()


def test_defaults_from_bounds_and_records():
    p = make_plant("prad")
    sc = Scaling.for_plant(p)
    np.testing.assert_allclose(sc.scale, [3, 3, 4, 4])
    np.testing.assert_allclose(sc.ref, [0, 0, 0, 0])
    assert sc.source == "bounds"
    assert Scaling.from_dict(sc.to_dict()) == sc
    assert Scaling.for_plant(SteeringPlant()).is_identity  # ±1 bounds: u = θ
    part = Scaling.from_bounds([-1, -2], [1, 2], scale=[None, 0.5])
    np.testing.assert_allclose(part.scale, [1.0, 0.5])
    with pytest.raises(ParameterError):
        Scaling(ref=[0, 0], scale=[1, -1])
    with pytest.raises(ShapeError):
        Scaling(ref=[0, 0], scale=[1, 1, 1])
    with pytest.raises(UnknownOptionError):
        Scaling.from_dict({**sc.to_dict(), "sclae": 1})


def test_identity_scaling_is_bit_for_bit():
    p = make_plant("prad")
    par = default_params(p)
    th0 = p.random_starts(3, rng=1)
    a = tune(p, SafeES(par, th0), 400, progress=False)
    b = tune(p, ScaledController(SafeES(par, th0), Scaling.identity(4)), 400, progress=False)
    for name in ("theta", "theta_hat", "J", "h", "G_J", "G_h", "eta_J", "eta_h", "correction"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_scaled_run_equals_the_plant_in_other_units():
    """ES in scaled units on the raw plant = ES on the plant whose knob unit is smaller.

    SteeringPlant(kick_per_unit=1) takes settings θ' = 5·θ (1 mrad instead of 5 mrad per
    unit); a Scaling with scale 1/5 makes the controller see the same numbers, so the runs
    agree to rounding (a multiply and a divide per conversion: ~1e-15 relative, grown by the
    closed loop to < 1e-10 over 200 steps).
    """
    u0 = detuned_start("unsafe")
    base = SteeringPlant(noise=False)
    unit = SteeringPlant(noise=False, kick_per_unit=1.0)
    par = default_params(base)
    a = tune(unit, SafeES(par, 5.0 * u0), 200, progress=False, record_exact=False)
    sc = Scaling(ref=(0.0, 0.0, 0.0), scale=(0.2, 0.2, 0.2))
    b = tune(base, ScaledController(SafeES(par, sc.to_scaled(u0)), sc), 200, progress=False,
             record_exact=False)  # fmt: skip
    np.testing.assert_allclose(a.theta_hat / 5.0, b.theta_hat, rtol=0, atol=1e-10)
    # recorded gradients are ∂/∂θ in each plant's own unit: a factor 5 between them
    np.testing.assert_allclose(a.G_J * 5.0, b.G_J, rtol=1e-8, atol=1e-10)


def test_newton_state_converts_and_restores():
    sc = Scaling(ref=(1.0, -1.0), scale=(2.0, 0.5), J_scale=3.0, h_scale=4.0)
    par = NewtonParams(dt=0.01, a=0.05, k=0.1, omega_f=1.0, omegas=(8.0, 10.0), warmup_steps=20)
    c1 = ScaledController(NewtonSafeES(par, [0.1, 0.2]), sc)
    for _ in range(60):
        th = c1.ask()
        c1.tell(float(th @ th), 1.0 - 0.1 * th[0])
    st1 = c1.get_state()
    c2 = ScaledController(NewtonSafeES(par, [0.1, 0.2]), sc)
    c2.set_state(st1)
    inner1, inner2 = c1.inner.get_state(), c2.inner.get_state()
    for f in ("theta_hat", "G_J", "eta_J", "G_h", "eta_h", "H_hat", "P"):
        np.testing.assert_allclose(getattr(inner2, f), getattr(inner1, f), rtol=1e-12, atol=1e-14)


def test_scales_from_estimates():
    Js, hs = scales_from_estimates([3.0, 4.0], [[0.6, 0.8]], [1.0, 1.0])
    assert Js == pytest.approx(5.0) and hs == pytest.approx([1.0])
    with pytest.raises(ParameterError, match="no response"):
        scales_from_estimates([0.0, 0.0], [[1.0, 0.0]], [1.0, 1.0])
