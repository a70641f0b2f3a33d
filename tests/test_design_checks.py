"""A design checked where it will be used (issue 20, part 3): the probe's curvature is used
only where its confidence interval excludes zero, Newton gets a positive-definite P or is
refused, the predicted steps carry an interval, and a model design is validated on starts
it did not see (exit 1 when that fails, naming the margin to relax)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from cbf_tune.cli.main import main
from cbf_tune.core.scaling import Scaling
from cbf_tune.design.probe import (
    DesignRefused,
    ProbeEstimate,
    check_curvature,
    design_from_probe,
    measured_steps,
)
from cbf_tune.design.report import step_interval
from cbf_tune.design.rules import DesignLimits
from cbf_tune.design.validate import Validation, _with_failures, steps_to_goal

BOUNDS = (-np.ones(2), np.ones(2))


def estimate(H, se_H, *, grad=(0.4, 0.2)) -> ProbeEstimate:
    """A probe's estimate of a 2-knob quadratic J with a linear, comfortably safe h."""
    H = np.asarray(H, dtype=float)
    return ProbeEstimate(
        theta=np.zeros(2), J=1.0, h=np.array([1.0]), grad_J=np.asarray(grad, dtype=float),
        grad_h=np.array([[0.1, -0.1]]), hessian_J=H, hessian_h=np.zeros((1, 2, 2)),
        se_grad_J=np.full(2, 1e-4), se_hessian_J=np.asarray(se_H, dtype=float),
        se_hessian_h=np.full((1, 2, 2), 1e-3), noise_J=1e-4, noise_h=np.array([1e-4]),
        a=np.full(2, 0.01), omegas=np.array([7.0, 11.0]), dt=0.01, samples=400,
    )  # fmt: skip


SC = Scaling.from_bounds(*BOUNDS)


def test_the_issues_curvature_estimates_are_not_used():
    # the issue's probe: curvatures -9.7, -244 and -106 ± 97 on a beamline whose true
    # curvatures are positive; the first two with standard errors of that probe's size
    H = np.diag([-9.7, -244.0])
    se = np.diag([12.0, 36.0])
    cc = check_curvature(estimate(H, se), SC, names=["A", "B"])
    assert not cc.use
    assert "A: curvature -9.7" in cc.reasons[0] and "contains 0" in cc.reasons[0]
    assert "B: curvature -244" in cc.reasons[1] and "< 0" in cc.reasons[1]
    # Newton: λ = -244 lies beyond its interval: not convex, refused
    assert cc.newton_hessian is None and "not convex" in cc.newton_reason


def test_resolved_curvature_is_used_and_newton_gets_it():
    H = np.array([[4.0, 0.5], [0.5, 2.0]])
    cc = check_curvature(estimate(H, np.full((2, 2), 0.05)), SC)
    assert cc.use and cc.reasons == ()
    # every eigenvalue resolved (λ > 2‖se‖₂ = 0.2): Newton's Hessian is the estimate itself
    np.testing.assert_allclose(cc.newton_hessian, H, rtol=1e-12)


def test_an_unresolved_eigenvalue_is_taken_at_its_upper_end():
    # eigenvalues 4 and 0.05, b = 2‖se‖₂ = 2·0.1·2 = 0.4 (se a constant 0.1 matrix: ‖·‖₂ = 0.2);
    # ∇J along the resolved direction only (a flat direction it does not point down)
    H = np.diag([4.0, 0.05])
    cc = check_curvature(estimate(H, np.full((2, 2), 0.1), grad=(0.4, 0.0)), SC)
    b = 2.0 * np.linalg.norm(np.full((2, 2), 0.1), 2)
    np.testing.assert_allclose(np.linalg.eigvalsh(cc.newton_hessian), [0.05 + b, 4.0])
    assert "upper end" in cc.newton_reason
    assert np.linalg.eigvalsh(cc.newton_hessian).min() > 0  # positive definite


def test_a_gradient_down_an_unresolved_valley_refuses_newton():
    # the valley start: ∇J mostly along the flat direction, whose curvature 0.05 ± 0.4 the
    # probe cannot resolve; Newton's P there would be a guess
    cc = check_curvature(estimate(np.diag([4.0, 0.05]), np.full((2, 2), 0.1), grad=(0.1, 0.4)), SC)
    assert cc.newton_hessian is None and "not resolved" in cc.newton_reason
    assert "94%" in cc.newton_reason  # 0.4² / (0.1² + 0.4²) of ‖∇J‖²


def test_nothing_resolved_refuses_newton():
    cc = check_curvature(estimate(np.diag([0.1, 0.05]), np.full((2, 2), 0.5)), SC)
    assert cc.newton_hessian is None and "none is resolved" in cc.newton_reason


@pytest.mark.integration  # two CasADi designs of a probe model (~10 s)
def test_a_probe_design_falls_back_to_first_order_and_says_so():
    lim = DesignLimits(dip=0.5)
    good = design_from_probe(
        estimate(np.diag([4.0, 2.0]), np.diag([0.1, 0.1])), lower=BOUNDS[0], upper=BOUNDS[1],
        limits=lim, interval_samples=16,
    )  # fmt: skip
    assert not any("curvature not used" in n for n in good.notes)
    # the second knob's curvature 2 ± 1.5: its interval (± 2 se) contains 0
    bad = design_from_probe(
        estimate(np.diag([4.0, 2.0]), np.diag([0.1, 1.5])), lower=BOUNDS[0], upper=BOUNDS[1],
        limits=lim, interval_samples=16,
    )  # fmt: skip
    note = next(n for n in bad.notes if "curvature not used" in n)
    assert "knob 1: curvature 2 ± 1.5" in note and "first-order rules" in note
    # both carry an interval of predicted steps, reported in the notes
    for d in (good, bad):
        assert d.step_interval is not None and any("predicted steps" in n for n in d.notes)
    # Newton on the unresolved probe: refused, with the reason
    with pytest.raises(DesignRefused, match=r"Newton refused.*positive-definite"):
        design_from_probe(
            estimate(np.diag([-4.0, 2.0]), np.diag([0.1, 0.1])), lower=BOUNDS[0],
            upper=BOUNDS[1], limits=lim, algo="newton",
        )  # fmt: skip


@pytest.mark.integration  # a CasADi Newton design of a probe model (~5 s)
def test_a_newton_probe_design_has_a_positive_definite_p():
    d = design_from_probe(
        estimate(np.array([[4.0, 1.0], [1.0, 2.0]]), np.full((2, 2), 0.05)),
        lower=BOUNDS[0], upper=BOUNDS[1], limits=DesignLimits(dip=0.5), algo="newton",
        interval_samples=16,
    )  # fmt: skip
    H0 = np.asarray(d.params.hessian0)
    assert np.linalg.eigvalsh(H0).min() > 0
    assert any("positive definite" in n for n in d.notes)


def test_measured_steps_count_the_running_mean_that_holds():
    J = np.r_[np.zeros(20), -np.ones(30)]
    # the 10-step mean first reaches -1 when the window holds only the -1s: step 30
    assert measured_steps(J, -1.0).tolist() == [30]
    assert measured_steps(J, -2.0).tolist() == [-1]
    # a transient: 10 steps at the goal, then back up for 15, then at the goal to the end
    J2 = np.r_[np.zeros(10), -np.ones(10), np.zeros(15), -np.ones(40)]
    assert measured_steps(J2, -1.0).tolist() == [20 + 15 + 10]
    # the run ends 5 steps after reaching the goal: it counts (held to the end)
    assert measured_steps(np.r_[np.zeros(10), -np.ones(15)], -1.0).tolist() == [20]


def test_steps_to_goal_must_hold_to_the_end():
    J = np.array([[3, 3], [1, 1], [3, 1], [1, 1]], dtype=float)
    # episode 0 reaches 1 at step 2, loses it at 3, holds from step 4; episode 1 from 2
    assert steps_to_goal(J, 1.0).tolist() == [4, 2]


def test_step_interval_counts_misses_as_infinite():
    assert step_interval(np.arange(1, 101)) == (5.0, 96.0)
    assert step_interval([-1] * 3 + [10] * 17)[1] == math.inf
    assert step_interval([-1] * 11 + [10] * 9) == (math.inf, math.inf)


def _validation(**kw) -> Validation:
    base = dict(
        episodes=100, seed=1, unsafe_starts=20, safe_starts=80, ended_safe=100, dipped=0,
        dip_tolerance=0.02, crossed=0, worst_h_safe=0.0, worst_h=-0.5,
        steps=np.full(100, 50), runaways=0, interval=(40.0, 60.0),
    )  # fmt: skip
    return _with_failures(Validation(**{**base, **kw}))


def test_validation_failures_name_the_margin_to_relax():
    assert _validation().ok
    assert "speed" in _validation(runaways=1, ended_safe=99).failures[0]
    assert "barrier_damping" in _validation(ended_safe=97).failures[0]
    # 3 of 80 dips are within 3 %; 3 % of 80 is 2.4
    assert _validation(dipped=2).ok
    assert "--limit dip" in _validation(dipped=3).failures[0]
    assert "barrier_damping" in _validation(dipped=3, crossed=3).failures[0]
    assert "--goal" in _validation(interval=(math.inf, math.inf)).failures[0]


@pytest.mark.integration  # a pRad design and 20 validation episodes (~10 s)
def test_a_design_whose_validation_fails_exits_1(tmp_path, capsys):
    out = tmp_path / "g.toml"
    # a barrier loop 100× slower than the default (k·c_eff = 0.002): the design's three
    # starts are safe, so its own margins hold; the validation's unsafe starts (a fifth of
    # the set) do not recover within the horizon
    code = main(["design", "prad", "--start", "random", "--episodes", "3", "--seed", "0",
                 "--limit", "barrier_damping=0.002", "--validate", "20",
                 "--out", str(out)])  # fmt: skip
    cap = capsys.readouterr()
    assert "validation (20 episodes, seed 1000, 4 unsafe" in cap.out
    assert "FAIL" not in cap.out.split("validation (")[0]  # every margin passes
    assert code == 1, cap.out + cap.err
    # each failure names the margin to relax (which one fails first depends on the barrier
    # and dither rules: measured, the unsafe ends with the dither margin, the dips without)
    fails = [line for line in cap.err.splitlines() if "validation FAILS" in line]
    assert fails and all(re.search(r"(raise|lower) --limit \w+", f) for f in fails), cap.err
    assert out.exists()  # written, as a design whose margin fails (the header says why)


@pytest.mark.integration  # a pRad design from one start and its validation (~10 s)
def test_a_single_start_design_says_where_it_holds(capsys):
    code = main(["design", "prad", "--validate", "5"])
    out = capsys.readouterr().out
    assert "valid only near it" in out and "--start random --episodes N" in out
    assert "validation (5 episodes" in out and "the design start, other noise seeds" in out
    assert code == 0, out
