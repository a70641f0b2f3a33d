"""The teaching page's computations (cbf_tune.teach.lesson), its CLI entry and its page
logic without a browser (the browser test is tests/test_teach_page.py)."""

from __future__ import annotations

import math
import tomllib
from types import SimpleNamespace

import numpy as np
import pytest

from cbf_tune import RunConfig, run
from cbf_tune.cli.main import build_parser, main
from cbf_tune.errors import CBFTuneError, ConfigError, ParameterError
from cbf_tune.teach.lesson import (
    Settings,
    barrier_bound,
    compute,
    make_page_filter,
    plane_view,
    teaching_plant,
    vector_field,
)
from cbf_tune.teach.step import step_view
from cbf_tune.teach.trace import trace

STEPS = 600  # enough to pass the warm-up (≤ 250 steps) and let the filter act


@pytest.fixture(scope="module")
def quad() -> object:
    return compute(Settings.for_plant("quadratic", steps=STEPS))


@pytest.fixture(scope="module")
def two() -> object:
    return compute(Settings.for_plant("two_constraints", steps=STEPS))


def test_settings_defaults_and_validation():
    s = Settings.for_plant("quadratic")
    assert (s.c, s.k, s.a, s.omega_f, s.m_plus, s.warmup_steps) == (1.0, 0.03, 0.05, 2.0, 1e4, 250)
    assert s.filter == "closed-form" and s.steps == 2000
    assert Settings.for_plant("two_constraints").filter == "qp"
    with pytest.raises(ParameterError, match="c must be"):
        s.replace(c=-1.0)
    with pytest.raises(ParameterError, match="theta0 must be two finite"):
        s.replace(theta0=(1.0, math.nan))
    with pytest.raises(CBFTuneError, match="filter must be"):
        s.replace(filter="cvxpy")
    with pytest.raises(ConfigError, match="2-knob plant"):
        teaching_plant("prad")
    with pytest.raises(ParameterError, match="closed form handles one"):
        compute(Settings.for_plant("two_constraints", filter="closed-form", steps=10))


@pytest.mark.parametrize(
    ("plant", "algo", "filt", "solver"),
    [
        ("quadratic", "safe", "closed-form", None),
        ("quadratic", "classical", "closed-form", None),
        ("two_constraints", "safe", "qp", "daqp"),
        ("nonconvex", "safe", "qp", "osqp"),
    ],
)
def test_trace_is_the_runner_bit_for_bit(plant, algo, filt, solver):
    """The page's trace (teach.trace) holds exactly what cbf_tune.run records, one episode."""
    cfg = RunConfig(plant=plant, algo=algo, filter=filt, solver=solver, steps=400,
                    params={"warmup_steps": 50}, record_exact=False)  # fmt: skip
    tr = trace(cfg)
    ref = run(cfg, progress=False)
    assert tr.error is None and tr.n_steps == ref.n_steps == 400
    for name in ("theta", "theta_hat", "J", "G_J", "correction"):
        np.testing.assert_array_equal(getattr(tr, name), getattr(ref, name)[:, 0], err_msg=name)
    np.testing.assert_array_equal(tr.t, ref.t)
    np.testing.assert_array_equal(tr.h, ref.h[:, 0])
    if algo == "safe":
        np.testing.assert_array_equal(tr.G_h, ref.G_h[:, 0])
        np.testing.assert_array_equal(tr.eta_h, ref.eta_h[:, 0])


def test_trace_stops_like_the_runner():
    cfg = RunConfig(plant="quadratic", algo="classical", steps=2000, record_exact=False,
                    params={"k": 0.04})  # fmt: skip
    tr, ref = trace(cfg), run(cfg, progress=False)
    assert tr.n_steps == ref.n_steps < 2000
    assert tr.error == ref.error and tr.error.startswith("BoundsError")
    np.testing.assert_array_equal(tr.theta_hat, ref.theta_hat[:, 0])


def test_lesson_exact_values_are_the_runners(quad):
    """The batched exact values along the Safe ES path equal the runner's per-step
    record_exact (one compiled CasADi graph, mapped or not: equal to rounding, 1e-12)."""
    cfg = quad.settings.run_config("safe")
    ref = run(RunConfig(**{**cfg.to_dict(), "record_exact": True}), progress=False)
    np.testing.assert_array_equal(ref.theta_hat[:, 0], quad.safe.theta_hat)
    np.testing.assert_allclose(quad.exact.grad_J, ref.grad_J[:, 0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(quad.exact.h, ref.h_exact[:, 0], rtol=1e-12, atol=1e-12)
    assert quad.classical.config.algo == "classical"
    np.testing.assert_array_equal(quad.classical.theta_hat[0], quad.safe.theta_hat[0])


def test_classical_run_and_field_reused_only_when_they_cannot_change(quad):
    c2 = compute(quad.settings.replace(c=3.0), previous=quad)
    assert c2.classical is quad.classical and c2.timings["classical"] == 0.0
    assert not np.array_equal(c2.safe.theta_hat, quad.safe.theta_hat)
    assert c2.field is not quad.field  # the field depends on c
    k2 = compute(quad.settings.replace(k=0.02), previous=quad)
    assert k2.field is quad.field  # … and not on k
    assert k2.classical is not quad.classical
    assert not np.array_equal(k2.classical.theta_hat, quad.classical.theta_hat)


def test_barrier_bound_formula():
    t = np.arange(10) * 0.5
    h = np.linspace(2.0, 1.0, 10)[:, None]
    b = barrier_bound(h, t, c=2.0, k=0.1, omega_f=3.0, warmup=4)
    assert np.isnan(b[:4]).all()
    np.testing.assert_allclose(b[4:, 0], h[4, 0] * np.exp(-0.6 * (t[4:] - t[4])), rtol=1e-15)


def test_bound_holds_on_the_teaching_run(quad):
    """Practical safety (paper eq. practical_safety_inequality) on the quadratic plant:
    h(θ̂) stays above h(t_w)·e^{−ckω_f(t−t_w)} up to the theorem's O(δ). Measured: the
    Safe ES run dips below the exponential by at most 0.0250 (at step 276, 26 steps after
    the warm-up, while the estimates catch up with the moving θ̂); 0.03 is that plus 20 %.
    Classical ES, from the same start, falls 0.76 below it within these 600 steps."""
    w = quad.settings.warmup_steps
    assert (quad.exact.h[w:, 0] - quad.bound[w:, 0]).min() > -0.03
    assert (quad.h_classical[w:, 0] - quad.bound[w:, 0]).min() < -0.5


def test_vector_field_is_the_filter_on_the_exact_gradients():
    """On the quadratic plant r = ∇Jᵀ∇h − c·h = 3√2 + (2 − c)·h (module docstring of
    plants.quadratic: ∇J = 2(θ − g), ∇h = −n), so with c = 5 the filter acts exactly where
    h < √2; with c = 1 everywhere in the window (h > −3√2 there)."""
    plant = teaching_plant("quadratic")
    view = plane_view(plant)
    h = view.arrow_exact.h[:, 0]
    for c, acts in ((5.0, h < math.sqrt(2.0)), (1.0, np.ones_like(h, dtype=bool))):
        s = Settings.for_plant("quadratic", c=c)
        fld = vector_field(view, make_page_filter(s), c=c, m_plus=1e4)
        clear = np.abs(h - math.sqrt(2.0)) > 1e-9  # no grid point sits on the switch line
        np.testing.assert_array_equal(fld.active[clear], acts[clear])
        # the filtered flow satisfies the CBF condition ∇hᵀ(−∇J + v) + c·h ≥ 0 (rounding:
        # 1e-9 on terms of size ~10) and binds where the filter acts
        gh = view.arrow_exact.grad_h[:, 0, :]
        cond = np.einsum("bi,bi->b", gh, fld.filtered) + c * h
        assert cond.min() > -1e-9
        np.testing.assert_allclose(cond[fld.active], 0.0, atol=1e-9)
        nom, filt = fld.segments(0.4)
        np.testing.assert_allclose(np.linalg.norm(nom - fld.base, axis=1), 0.4, rtol=1e-12)
        assert (np.linalg.norm(filt - fld.base, axis=1) <= 0.6 + 1e-12).all()


def test_step_view_closed_form(quad):
    s = quad.settings
    warm = step_view(quad, 10)
    assert not warm.adapting and not warm.v_recorded.any()
    i = STEPS - 1
    sv = step_view(quad, i)
    assert sv.adapting and sv.active and sv.filter_name == "closed-form"
    # the re-solve (numpy closed form) and the run's step (the CasADi kernel) agree to
    # rounding on v of size ~1
    np.testing.assert_allclose(sv.v, sv.v_recorded, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sv.v, sv.A * sv.G_h[0], rtol=1e-12)
    expected = min(1.0 / sv.gh_norm2[0], s.m_plus) * max(-sv.nominal_margin[0], 0.0)
    assert pytest.approx(expected, rel=1e-12) == sv.A
    assert sv.margin[0] == pytest.approx(0.0, abs=1e-12)  # active: the row binds
    assert sv.active_rows == [0]
    with pytest.raises(ParameterError, match="step must be in"):
        step_view(quad, STEPS)


def test_step_view_qp_two_rows(two):
    """two_constraints with c = 1: both QP rows bind from the start of the adaptation
    (plants.two_constraints docstring); on the estimates they do in most steps."""
    s = two.settings
    views = [step_view(two, i) for i in range(s.warmup_steps, STEPS, 25)]
    both = [sv for sv in views if sv.active_rows == [0, 1]]
    assert len(both) >= len(views) // 2
    for sv in views:
        assert sv.filter_name == "qp:daqp"
        # verified QP solutions hold every row to the filter's feasibility_tol (1e-9, in
        # units of G_J, relative to 1 + |r̂|)
        assert (sv.margin > -1e-8 * (1 + np.abs(sv.nominal_margin))).all()
        np.testing.assert_allclose(sv.v, sv.v_recorded, rtol=1e-9, atol=1e-10)
        for row in sv.rows:
            if row.binding:
                assert abs(row.margin) <= 1e-7 * (1 + abs(row.r_hat))


def test_toml_export_loads_in_cbf_tune_run(quad, tmp_path):
    text = quad.settings.replace(theta0=(-1.0, -1.25)).to_toml()
    d = tomllib.loads(text)
    assert d["plant"] == "quadratic" and d["params"]["c"] == 1.0 and d["theta0"] == [-1.0, -1.25]
    path = tmp_path / "teach.toml"
    path.write_text(text, encoding="utf-8")
    from cbf_tune.cli.main import _config_from_args

    args = build_parser().parse_args(["run", "--config", str(path)])
    cfg = _config_from_args(args)
    want = quad.settings.replace(theta0=(-1.0, -1.25)).run_config("safe")
    assert {**cfg.to_dict(), "record_exact": False} == want.to_dict()


def test_cli_teach_errors(capsys):
    assert main(["teach"]) == 2
    assert "--serve" in capsys.readouterr().err
    assert main(["teach", "--serve", "--set", "dt=0.1", "--no-open"]) == 2
    assert "sliders set c, k, a" in capsys.readouterr().err
    assert main(["teach", "--serve", "--port", "70000", "--no-open"]) == 2
    assert main(["teach", "--serve", "prad", "--no-open"]) == 2
    assert "2-knob plant" in capsys.readouterr().err


# ------------------------------------------------------- the page, without a browser
@pytest.mark.integration  # needs the teach extra (Panel), installed for the slow tier
def test_page_callbacks():
    pytest.importorskip("panel", reason="the teach extra (Panel) is not installed")
    from cbf_tune.teach.page import TeachPage

    page = TeachPage(Settings.for_plant("quadratic", steps=400))
    first = page.lesson
    assert page.figures.src["safe_path"].data["x"][0] == -1.5
    page._on_tap(SimpleNamespace(x=-1.0, y=-2.0))
    assert page.settings.theta0 == (-1.0, -2.0)
    assert page.figures.src["start"].data == {"x": [-1.0], "y": [-2.0]}
    page._on_tap(SimpleNamespace(x=9.0, y=0.0))  # outside the knob bounds [−5, 5]
    assert page.settings.theta0 == (-1.0, -2.0) and "not applied" in page.status.object
    page._on_filter(SimpleNamespace(new="QP"))
    assert 'data-filter="qp:daqp"' in page.side.object and "active rows" in page.side.object
    page._on_step(SimpleNamespace(new=100))
    assert 'data-step="100"' in page.side.object and "warm-up" in page.side.object
    page._on_plant(SimpleNamespace(new="two_constraints"))
    assert page.w_filter.options == ["QP"] and page.lesson.plant.m == 2
    assert page.lesson is not first
    assert page._toml().read().startswith("# Safe ES run exported")


@pytest.mark.integration  # needs the teach extra (Panel), installed for the slow tier
def test_a_run_that_leaves_the_bounds_is_drawn_up_to_there(quad):
    """With k = 0.04 Classical ES wanders out of the knob bounds [−5, 5] (its estimate's
    ripple, see the G plots); the lesson keeps it up to the step it stopped at and says so."""
    lesson = compute(quad.settings.replace(k=0.04, steps=2000), previous=quad)
    assert lesson.classical.n_steps < 2000 and lesson.safe.n_steps == 2000
    assert lesson.notes and lesson.notes[0].startswith("Classical ES stopped at step")
    n = lesson.classical.n_steps
    assert np.isnan(lesson.h_classical[n:]).all() and np.isfinite(lesson.h_classical[:n]).all()
    sv = step_view(lesson, 1999)
    pytest.importorskip("panel", reason="the teach extra (Panel) is not installed")
    from cbf_tune.teach.draw import Figures

    fig = Figures(lesson)
    fig.draw(lesson)
    fig.draw_step(lesson, sv)  # the Classical ES mark rests at its last step
    assert fig.src["classical_now"].data["x"] == [lesson.classical.theta_hat[-1, 0]]


@pytest.mark.integration  # needs the teach extra (Panel), installed for the slow tier
def test_serve_reports_a_port_in_use(capsys):
    pytest.importorskip("panel", reason="the teach extra (Panel) is not installed")
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        code = main(["teach", "--serve", "--port", str(port), "--no-open", "--steps", "300"])
    assert code == 2
    assert f"cannot listen on 127.0.0.1:{port}" in capsys.readouterr().err


# ------------------------------------------------- issue 24: export, words, switches
def test_exported_toml_draws_the_same_png(quad, tmp_path, capsys):
    """The page's TOML gives back its settings, and ``cbf-tune teach --config`` draws the
    PNG the page exports, byte for byte; the PNG's caption names the parameters and start."""
    pytest.importorskip("matplotlib")
    from cbf_tune.teach.export import caption, lesson_png

    s = quad.settings.replace(theta0=(-2.0, 2.5), c=2.5)
    path = tmp_path / "teach.toml"
    path.write_text(s.to_toml(), encoding="utf-8")
    assert Settings.load(path) == s
    lesson = compute(s)
    text = caption(lesson)
    for part in ("c = 2.5", "k = 0.03", "a = 0.05", "ω_f = 2", "M⁺ = 10000", "600 steps",
                 "start θ̂₀ = (-2, 2.5)"):  # fmt: skip
        assert part in text, part
    out = tmp_path / "again.png"
    assert main(["teach", "--config", str(path), "--out", str(out)]) == 0
    assert out.read_bytes() == lesson_png(lesson)
    assert main(["teach", "quadratic", "--config", str(path), "--out", str(out)]) == 2
    bad = tmp_path / "classical.toml"
    bad.write_text(s.to_toml().replace('algo = "safe"', 'algo = "classical"'), encoding="utf-8")
    with pytest.raises(ConfigError, match="Safe ES run config"):
        Settings.load(bad)


def test_one_vocabulary_for_h(quad):
    """Records, the run summary and the page say "measured at θ" and "exact at θ̂"."""
    from cbf_tune.runs.schema import H_EXACT, H_MEASURED, SCHEMA

    assert H_MEASURED in SCHEMA["h"].description and H_EXACT in SCHEMA["h_exact"].description
    res = run(RunConfig(plant="quadratic", steps=50), progress=False)
    assert f"min h, h<0: h {H_MEASURED}" in str(res.summary())


@pytest.mark.integration  # needs the teach extra (Panel), installed for the slow tier
def test_the_page_status_says_which_h(quad):
    pytest.importorskip("panel", reason="the teach extra (Panel) is not installed")
    from cbf_tune.teach.page import TeachPage
    from cbf_tune.teach.words import H_EXACT, H_MEASURED

    page = TeachPage(quad.settings, lesson=quad)
    assert f"min h {H_EXACT}" in page.status.object and f"min h {H_MEASURED}" in page.status.object


def test_a_stop_is_said_in_the_lessons_words(quad):
    from cbf_tune.teach.lesson import explain_stop

    msg = explain_stop(
        "BoundsError: theta[0, 1] = -5.13 (theta2) is outside its bounds [-5, 5] 1 (1 value(s)"
        " out of bounds in all); keep settings within plant.lower/plant.upper, or create the "
        "plant with out_of_bounds='clip'"
    )
    assert "theta2 = -5.13 is outside [-5, 5]" in msg and "smaller k or a" in msg
    assert "Error" not in msg and "out_of_bounds" not in msg
    lesson = compute(quad.settings.replace(k=0.09, warmup_steps=0, steps=2000), previous=quad)
    assert lesson.notes and "left the knob range" in lesson.notes[0]


def test_bound_check_and_theorem_text():
    from cbf_tune.teach.lesson import bound_check
    from cbf_tune.teach.text import THEOREM, bound_html

    s = Settings.for_plant("nonconvex", steps=2000)
    lesson = compute(s)
    chk = bound_check(lesson)
    # the measurement: below the bound for 96 % of the run, by up to 0.20
    assert 0.9 < chk.fraction_below < 1.0 and 0.1 < chk.worst_gap < 0.3
    assert "O(a)" in THEOREM and "O(1/\\omega)" in THEOREM and "vanishing" in THEOREM
    text = bound_html(chk, s)
    assert f"below the drawn bound at {100 * chk.fraction_below:.0f} %" in text


@pytest.mark.integration  # needs the teach extra (Panel), installed for the slow tier
def test_a_problem_switch_keeps_the_figures_models():
    """One set of Bokeh models serves every plant (issue 24, item 2), and a switch sets the
    released value of every slider (item 1)."""
    pytest.importorskip("panel", reason="the teach extra (Panel) is not installed")
    from cbf_tune.teach.page import TeachPage

    page = TeachPage(Settings.for_plant("quadratic", steps=300))
    ids = {m.id for m in page.figures.plane.references()}
    with_c = page.sliders["c"]
    page._on_slider(SimpleNamespace(obj=with_c, new=3.4))
    assert page.settings.c == 3.4
    for plant in ("two_constraints", "nonconvex", "quadratic"):
        page._on_plant(SimpleNamespace(new=plant))
        assert with_c.value == with_c.value_throttled == 1.0
    assert {m.id for m in page.figures.plane.references()} == ids
    labels = [it.label["value"] for it in page.figures.barrier_items if it.visible]
    assert labels == ["barrier h = 0"]
    page._on_plant(SimpleNamespace(new="two_constraints"))
    labels = [it.label["value"] for it in page.figures.barrier_items if it.visible]
    assert labels == ["barrier h₁ = 0", "barrier h₂ = 0"]
