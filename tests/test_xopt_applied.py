"""SafeESGenerator with its default gains keeps the points Xopt evaluates feasible (the
dither counted in the barrier, cbf_tune.core.trust), not only θ̂ (skipped without xopt)."""

from __future__ import annotations

import pytest

pytest.importorskip("xopt")

from xopt import VOCS, Evaluator, Xopt

from cbf_tune.xopt import SafeESGenerator

STEPS = 1000


def _loop(**gen_kw):
    vocs = VOCS(
        variables={"x": [-1.0, 1.0], "y": [-1.0, 1.0]},
        objectives={"f": "MINIMIZE"},
        constraints={"c": ["LESS_THAN", 1.0]},
    )

    def fn(d):
        return {"f": (d["x"] - 1) ** 2 + (d["y"] - 1) ** 2, "c": d["x"] + d["y"]}

    gen = SafeESGenerator(vocs=vocs, initial_point={"x": 0.0, "y": 0.0}, **gen_kw)
    X = Xopt(generator=gen, evaluator=Evaluator(function=fn), vocs=vocs)
    for _ in range(STEPS):
        X.step()
    g = X.generator
    x, y = g.problem.from_normalized(g.theta_hat_normalized)
    return X.data["c"].to_numpy(), g.es_params.warmup_steps, fn({"x": x, "y": y})["f"]


@pytest.mark.integration
def test_default_gains_keep_evaluated_points_feasible():
    """Minimize (x−1)² + (y−1)² s.t. x + y ≤ 1 in a plain Xopt loop, default gains.

    The constrained optimum is f = 0.5 at x = y = 0.5. The dither (a = 0.1 half-ranges
    per variable) moves x + y by up to 0.2, so an evaluated point can be feasible only
    when θ̂ keeps x + y ≤ 0.8 + 0.05: f(θ̂) ≥ 2·0.575² = 0.66. The margins: every
    evaluated point after the warm-up has x + y ≤ 1.05 (measured max 1.021), and at the
    end f(θ̂) ≤ 0.7 (measured 0.688). With the paper's untightened law (dither_margin 0)
    the same loop evaluates x + y up to about 1.2.
    """
    c, W, f_end = _loop()
    assert c[W:].max() <= 1.05
    assert f_end <= 0.7
    c0, W0, _ = _loop(params={"dither_margin": 0.0, "trust_radius": float("inf")})
    assert c0[W0:].max() > 1.1  # the check has teeth: the paper's law goes past it
