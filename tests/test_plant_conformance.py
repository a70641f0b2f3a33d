"""The conformance checker: each named check fails a deliberately broken plant with its
exact message, passes a correct one, and is skipped where it does not apply.

``Good`` is a small correct plant written without CasADi (J = x + 2y, h = 1 − x, one
signal), so every check runs on it. Each broken plant changes one thing.
"""

from __future__ import annotations

import re
import warnings
from typing import ClassVar

import numpy as np
import pytest

from cbf_tune.errors import PlantError, UnknownOptionError
from cbf_tune.plant_api import (
    CHECKS,
    CheckFailed,
    Exact,
    Knob,
    Measurement,
    Plant,
    SignalInfo,
    check_plant,
)
from cbf_tune.plant_api.conformance import CheckOptions

ES = {"dt": 0.01, "a": 0.05, "k": 0.05, "omega_f": 2.0, "omegas": (7.0, 11.0), "steps": 300}


class Good(Plant):
    """J = x + 2y, h = 1 − x, signal s = x; linear, so central differences are exact up to
    rounding (≈ eps/step = 1e-10 relative, far below the checker's rtol = 1e-6)."""

    name = "good"
    version = "1"
    knobs = (Knob("x", "A", 0.0, -1.0, 1.0), Knob("y", "A", 0.5, -1.0, 1.0))
    cost = SignalInfo("J", "A")
    safety = (SignalInfo("h", "1"),)
    es_defaults: ClassVar[dict] = ES

    @property
    def signal_info(self):
        return (SignalInfo("s", "A", "the first knob"),)

    def exact(self, theta, *, t=0.0):
        th, batched = self.check_theta(theta)
        B = th.shape[0]
        J = th[:, 0] + 2.0 * th[:, 1]
        h = (1.0 - th[:, 0])[:, None]
        gJ = np.tile([1.0, 2.0], (B, 1))
        gh = np.tile([[-1.0, 0.0]], (B, 1, 1))
        if batched:
            return Exact(J, h, gJ, gh, {"s": th[:, 0].copy()}, t)
        return Exact(J[0], h[0], gJ[0], gh[0], {"s": float(th[0, 0])}, t)

    def measure(self, theta, *, t=0.0):
        ex = self.exact(theta, t=t)
        return Measurement(ex.J, ex.h, ex.signals, t)


def _settings(plant):
    return CheckOptions().settings(plant)


# --------------------------------------------------------------------------- broken plants
class NoVersion(Good):
    version = ""


class IntVersion(Good):
    version = 1


class DuplicateKnobs(Good):
    knobs = (Knob("x", "A", 0.0, -1.0, 1.0), Knob("x", "A", 0.5, -1.0, 1.0))


class UnnamedSafety(Good):
    safety = (SignalInfo("", "1"),)


class UnnamedCost(Good):
    cost = SignalInfo("", "A")


class OneFrequency(Good):
    es_defaults: ClassVar[dict] = {**ES, "omegas": (7.0,)}


class UnknownDefault(Good):
    es_defaults: ClassVar[dict] = {**ES, "gain": 0.1}


class CoarseStep(Good):
    es_defaults: ClassVar[dict] = {**ES, "dt": 0.1}  # ω·dt = 1.1 > 1: ESParams warns


class ZeroSteps(Good):
    es_defaults: ClassVar[dict] = {**ES, "steps": 0}


class StartsOutside(Good):
    def random_starts(self, count, *, rng=None, spread=0.2):
        return np.full((count, self.n), 5.0)


class StartsUnseeded(Good):
    def random_starts(self, count, *, rng=None, spread=0.2):
        g = np.random.default_rng()  # ignores rng: not reproducible
        return self.default + 0.01 * g.uniform(-1, 1, (count, self.n))


class SingleAsBatch(Good):
    def measure(self, theta, *, t=0.0):
        m = super().measure(theta, t=t)
        return Measurement(np.atleast_1d(m.J), m.h, m.signals, t)


class BatchFlatH(Good):
    def measure(self, theta, *, t=0.0):
        m = super().measure(theta, t=t)
        return Measurement(m.J, m.h[:, 0] if np.ndim(m.h) == 2 else m.h, m.signals, t)


class UndescribedSignal(Good):
    def measure(self, theta, *, t=0.0):
        m = super().measure(theta, t=t)
        return Measurement(m.J, m.h, {**m.signals, "t": m.signals["s"]}, t)


class MissingSignalInExact(Good):
    def exact(self, theta, *, t=0.0):
        ex = super().exact(theta, t=t)
        return Exact(ex.J, ex.h, ex.grad_J, ex.grad_h, {}, t)

    def measure(self, theta, *, t=0.0):
        m = super().measure(theta, t=t)
        arr = self.check_theta(theta)[0][:, 0]
        return Measurement(m.J, m.h, {"s": arr.copy() if np.ndim(m.J) else float(arr[0])}, t)


class UnseededNoise(Good):
    @property
    def noisy(self):
        return True

    def measure(self, theta, *, t=0.0):
        m = super().measure(theta, t=t)
        noise = np.random.default_rng().normal(0.0, 0.01, np.shape(m.J))
        return Measurement(m.J + noise, m.h, m.signals, t)


class AcceptsNaN(Good):
    def measure(self, theta, *, t=0.0):
        return super().measure(np.nan_to_num(np.asarray(theta, dtype=float)), t=t)


class WrongShapeError(Good):
    def measure(self, theta, *, t=0.0):
        if np.shape(theta)[-1] != self.n:
            raise ValueError("bad theta")
        return super().measure(theta, t=t)


class SilentClip(Good):
    def measure(self, theta, *, t=0.0):
        if np.shape(theta)[-1] == self.n:
            theta = np.clip(theta, self.lower, self.upper)
        return super().measure(theta, t=t)


class FlatGradH(Good):
    def exact(self, theta, *, t=0.0):
        ex = super().exact(theta, t=t)
        gh = ex.grad_h if np.ndim(ex.J) else ex.grad_h[0]
        return Exact(ex.J, ex.h, ex.grad_J, gh, ex.signals, t)


class SingleDiffers(Good):
    def exact(self, theta, *, t=0.0):
        ex = super().exact(theta, t=t)
        J = ex.J if np.ndim(ex.J) else ex.J + 1.0  # one setting: J off by 1
        return Exact(J, ex.h, ex.grad_J, ex.grad_h, ex.signals, t)


class HiddenNoise(Good):
    def measure(self, theta, *, t=0.0):
        m = super().measure(theta, t=t)
        return Measurement(m.J + 0.01, m.h, m.signals, t)


class WrongGradient(Good):
    def exact(self, theta, *, t=0.0):
        ex = super().exact(theta, t=t)
        return Exact(ex.J, ex.h, ex.grad_J * 0 + np.array([2.0, 2.0]), ex.grad_h, ex.signals, t)


def _single_differs_message():
    th = _settings(Good())[0]
    one = th[0] + 2 * th[1]
    return (
        f"exact(settings[0]).J = {np.array2string(np.asarray(one + 1.0), precision=6)} differs "
        f"from row 0 of the batch, {np.array2string(np.asarray(one), precision=6)}"
    )


#: (broken plant, the check it fails, that check's exact message, every check that fails)
BROKEN = [
    (
        NoVersion,
        "version",
        "NoVersion.version is ''; set the class attribute version to a non-empty str (e.g. "
        'version = "1") and change it whenever the model changes, so that replay refuses '
        "records made with another model",
        None,
    ),
    (
        IntVersion,
        "version",
        "IntVersion.version is 1; set the class attribute version to a non-empty str (e.g. "
        'version = "1") and change it whenever the model changes, so that replay refuses '
        "records made with another model",
        None,
    ),
    (DuplicateKnobs, "knobs", "knobs: names must be unique, repeated: x", None),
    (UnnamedSafety, "cost and safety described", "safety[0] has an empty name", None),
    (
        UnnamedCost,
        "cost and safety described",
        "cost is SignalInfo(name='', unit='A', description=''); set cost = SignalInfo(name, "
        "unit, description)",
        None,
    ),
    (
        OneFrequency,
        "es_defaults parse as ESParams",
        "es_defaults do not parse as ESParams for 2 knobs: ParameterError: omegas has 1 "
        "frequencies but there are 2 parameters; give exactly 2 distinct frequencies [rad/s]",
        None,
    ),
    (
        UnknownDefault,
        "es_defaults parse as ESParams",
        "es_defaults do not parse as ESParams for 2 knobs: UnknownOptionError: unknown ES "
        "parameter 'gain'; valid ES parameters are: dt, a, k, omega_f, omegas, c, m_plus, "
        "warmup_steps, penalty, trust_radius, dither_margin, dip_allowance",
        None,
    ),
    (
        CoarseStep,
        "es_defaults parse as ESParams",
        "es_defaults do not parse as ESParams for 2 knobs: CBFTuneWarning: ω·dt = 1.1 > 1 for "
        "ω = 11 rad/s and dt = 0.1 s: fewer than ~6 samples per dither period; the gradient "
        "estimate will be poor. Use dt <= 0.09091 s",
        None,
    ),
    (
        ZeroSteps,
        "es_defaults parse as ESParams",
        "es_defaults['steps'] must be an int >= 1 (the episode length), got 0",
        None,
    ),
    (
        StartsOutside,
        "random_starts within bounds",
        "random_starts(5, rng=0, spread=0.2)[0, 0] = 5 (x) is outside its bounds [-1, 1]; "
        "clip the starts to plant.lower/plant.upper",
        None,
    ),
    (
        StartsUnseeded,
        "random_starts within bounds",
        "random_starts(5, rng=0, spread=0.2) differs between two calls with the same seed",
        None,
    ),
    (
        SingleAsBatch,
        "measure one setting",
        "measure(default) returned J of shape (1,) and h of shape (1,); one setting must give "
        "J of shape () and h of shape (1,)",
        None,
    ),
    (
        BatchFlatH,
        "measure a batch",
        "measure of 5 settings returned J of shape (5,) and h of shape (5,); a batch must give "
        "J of shape (5,) and h of shape (5, 1)",
        {"measure a batch", "noise-free measure equals exact"},  # it compares the shapes too
    ),
    (
        UndescribedSignal,
        "signals match signal_info",
        "measure(default).signals has ['s', 't'] but signal_info names ['s'] (missing [], not "
        "described ['t']); describe every signal in signal_info and return each",
        None,
    ),
    (
        MissingSignalInExact,
        "signals match signal_info",
        "exact(default).signals has [] but signal_info names ['s'] (missing ['s'], not "
        "described []); describe every signal in signal_info and return each",
        None,
    ),
    (
        UnseededNoise,
        "reset(seed) reproducibility",
        "two measurements after reset(seed=0) differ; draw all noise from the generator that "
        "reset(seed=...) re-seeds (self.rng)",
        None,
    ),
    (
        AcceptsNaN,
        "NaN setting raises NonFiniteError",
        "measure(a setting with NaN) raised no NonFiniteError; validate settings with "
        "plant.check_theta(theta)",
        None,
    ),
    (
        WrongShapeError,
        "wrong shape raises ShapeError",
        "measure(3 values) raised ValueError instead of ShapeError: bad theta",
        None,
    ),
    (
        SilentClip,
        "out-of-bounds setting raises BoundsError",
        "measure(a setting above the upper bound) raised no BoundsError; validate settings "
        "with plant.check_theta(theta)",
        None,
    ),
    (
        FlatGradH,
        "exact shapes and finite",
        "exact(default) returned shapes (J, h, grad_J, grad_h) = ((), (1,), (2,), (2,)), "
        "expected ((), (1,), (2,), (1, 2))",
        # the flat ∇h also differs from central differences of h: (−1, 0) read as two rows
        {"exact shapes and finite", "gradients match central differences"},
    ),
    (SingleDiffers, "exact batch equals single", _single_differs_message(), None),
    (
        HiddenNoise,
        "noise-free measure equals exact",
        "the plant says it is noise-free (noisy is False) but measure differs from exact by "
        "up to 0.01 in J and 0 in h; report noisy = True if measure adds noise",
        None,
    ),
    (
        # at the default (0, 0.5) central differences of x + 2y give (1, 2) to ~1e-10, so
        # error/tolerance = ‖(1, 0)‖ / (1e-6·‖(2, 2)‖ + 1e-9) = 3.534e5 at every setting
        WrongGradient,
        "gradients match central differences",
        "∇J at the default = [0.  0.5] is [2. 2.], central differences give [1. 2.]: "
        "error/tolerance = 3.53e+05 with rtol=1e-06, atol=1e-09 (6 of 6 settings fail); "
        "exact() must return the derivative of the J and h it returns",
        None,
    ),
]


def test_the_good_plant_passes_every_check():
    report = check_plant(Good())
    assert [r.name for r in report.results] == [c.name for c in CHECKS]
    assert report.ok and not any(r.skipped for r in report.results), str(report)


def test_every_check_has_a_broken_plant():
    assert {name for _, name, _, _ in BROKEN} == {c.name for c in CHECKS}


@pytest.mark.parametrize(
    ("cls", "name", "message", "failing"), BROKEN, ids=[b[0].__name__ for b in BROKEN]
)
def test_broken_plant_fails_its_check_with_the_exact_message(cls, name, message, failing):
    plant = cls()
    report = check_plant(plant, raise_on_failure=False)
    assert not report.ok
    assert report[name].detail == message
    assert {r.name for r in report.failures} == (failing or {name}), str(report)
    # the check's function, called alone, raises the same message (Gymnasium style)
    func = next(c.func for c in CHECKS if c.name == name)
    with pytest.raises(CheckFailed) as info:
        func(plant, CheckOptions())
    assert str(info.value) == message


def test_check_plant_raises_on_failure_by_default():
    with pytest.raises(PlantError, match=re.escape("[FAIL] version: NoVersion.version is ''")):
        check_plant(NoVersion())
    assert issubclass(CheckFailed, PlantError)


class MeasureOnly(Plant):
    """Good's J and h without an exact model, es_defaults or signals (and no version)."""

    name = "measure_only"
    knobs = Good.knobs
    cost = Good.cost
    safety = Good.safety

    def measure(self, theta, *, t=0.0):
        ex = Good.exact(self, theta, t=t)
        return Measurement(ex.J, ex.h, {}, t)


def test_a_plant_without_its_own_version_fails():
    """Plant.version is empty: a plant that never sets one does not conform."""
    assert Plant.version == "" and "version" not in vars(MeasureOnly)
    report = check_plant(MeasureOnly(), raise_on_failure=False)
    assert [r.name for r in report.failures] == ["version"]


def test_checks_that_do_not_apply_are_skipped_with_the_reason():
    class Versioned(MeasureOnly):
        version = "1"

    report = check_plant(Versioned(out_of_bounds="clip"), raise_on_failure=False)
    assert report.ok, str(report)
    skipped = {r.name: r.detail for r in report.results if r.skipped}
    no_model = "no exact model (the plant does not implement exact)"
    assert skipped == {
        "es_defaults parse as ESParams": (
            "es_defaults is empty: runs need the ES parameters from --set or a config file"
        ),
        "out-of-bounds setting raises BoundsError": (
            "the plant clips settings to the bounds (out_of_bounds='clip')"
        ),
        "exact shapes and finite": no_model,
        "exact batch equals single": no_model,
        "noise-free measure equals exact": no_model,
        "gradients match central differences": no_model,
    }
    assert "[skip] exact batch equals single: no exact model" in str(report)


def test_noisy_model_plant_skips_only_the_noise_free_check():
    noisy = UnseededNoise()
    report = check_plant(noisy, skip={"reset(seed) reproducibility"}, raise_on_failure=False)
    assert report.ok, str(report)
    assert report["noise-free measure equals exact"].skipped
    assert report["noise-free measure equals exact"].detail == "the plant is noisy (noisy is True)"
    assert report["reset(seed) reproducibility"].detail == "skipped by the caller"


def test_skip_names_are_checked():
    with pytest.raises(UnknownOptionError, match="did you mean 'version'"):
        check_plant(Good(), skip={"versoin"})


def test_unexpected_exception_in_a_check_is_reported_not_raised():
    class Exploding(Good):
        def random_starts(self, count, *, rng=None, spread=0.2):
            raise RuntimeError("boom")

    report = check_plant(Exploding(), raise_on_failure=False)
    assert report["random_starts within bounds"].detail == (
        "random_starts(5, rng=0, spread=0.2) raised RuntimeError: boom"
    )
    assert [r.name for r in report.failures] == ["random_starts within bounds"]


def test_report_lookup_of_an_unknown_check():
    with pytest.raises(KeyError, match="no check 'nope'"):
        check_plant(Good())["nope"]


def test_coarse_step_warning_does_not_escape_the_check():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_plant(CoarseStep(), raise_on_failure=False)
