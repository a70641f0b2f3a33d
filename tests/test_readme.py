"""The README's examples run as written (a new user copies them), and the numbers it states
are the numbers they produce: each is read from the README's text, so a README edited
without re-measuring fails here."""

import importlib
import re
import shlex
from pathlib import Path

import pytest

from cbf_tune import load_record
from cbf_tune.cli.main import main

#: Slow tier (pytest -m integration, after the fast tier in .ci/run): the README examples.
pytestmark = pytest.mark.integration

README = Path(__file__).resolve().parent.parent / "README.md"
TEXT = README.read_text(encoding="utf-8")
BLOCKS = re.findall(r"```python\n(.*?)```", TEXT, flags=re.S)


def _section(title: str) -> str:
    """The README's text under ``## title`` (up to the next heading of that level)."""
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## )", TEXT, flags=re.S | re.M)
    assert match, f"README has no section {title!r}"
    return match.group(1)


def _number(text: str) -> float:
    return float(text.replace("−", "-").replace(",", ""))


def _ws(pattern: str) -> str:
    """``pattern`` with each space matching any run of whitespace (the README's line breaks)."""
    return pattern.replace(" ", r"\s+")


def _stated(text: str, pattern: str) -> tuple[str, ...]:
    """The groups of ``pattern`` in ``text`` (the README must still say it)."""
    match = re.search(pattern, text, flags=re.S)
    assert match, f"the README no longer says {pattern!r}; update this test with it"
    return match.groups()


def _as_stated(measured: float, stated: str) -> bool:
    """``measured`` written with the digits of ``stated`` (1.2e-4, −0.155, 35) is ``stated``."""
    s = stated.replace("−", "-")
    if "e" in s:
        mant, exp = s.split("e")
        decimals = len(mant.split(".")[1]) if "." in mant else 0
        return f"{measured:.{decimals}e}" == f"{float(mant):.{decimals}f}e{int(exp):+03d}"
    decimals = len(s.split(".")[1]) if "." in s else 0
    return f"{measured:.{decimals}f}" == f"{float(s):.{decimals}f}"


def test_readme_has_python_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_example_runs(index, tmp_path, monkeypatch):
    # an example for an optional extra (xopt) skips where the extra is not installed; .ci/run
    # runs this file again after installing the extras
    for module in re.findall(r"^(?:from|import) (\w+)", BLOCKS[index], flags=re.M):
        if module != "cbf_tune":
            pytest.importorskip(module)
    monkeypatch.chdir(tmp_path)  # examples may write files (prad.nc)
    exec(compile(BLOCKS[index], f"README.md example {index + 1}", "exec"), {})


def test_readme_main_job_numbers(tmp_path, monkeypatch, capsys):
    """Section "Two commands": the main job's command (taken from the README's bash block) gives
    the steps, the unsafe start, the beam loss and the fall of J that the text states."""
    text = _section("Two commands")
    command = _stated(text, r"```bash\n[^\n]*?&& (cbf-tune run [^\n]*)\n```")[0]
    argv = shlex.split(command)[1:]
    monkeypatch.chdir(tmp_path)
    assert main([*argv, "--quiet"]) == 0
    out = Path(argv[argv.index("--out") + 1])
    rec = load_record(out / "record.nc")
    (steps,) = _stated(text, r"for ([\d,]+) steps")
    spread, seed = _stated(text, r"a ±(\d+) % random start, seed (\d+)")
    assert rec.n_steps == _number(steps)
    assert rec.config["spread"] == _number(spread) / 100 and rec.config["seed"] == int(seed)
    assert f"--seed {seed}" in command and "--start random" in command
    b0, h0, loss = _stated(text, r"h = b − ([\d.]+) = (−?[\d.]+), i\.e\. ([\d.]+) % beam loss")
    h_start = float(rec.h[0, 0, 0])
    assert _as_stated(h_start, h0), (h_start, h0)
    # h = b − b₀ with b the transmitted fraction: the loss is 1 − b = 1 − (h + b₀)
    assert _as_stated(100 * (1 - (h_start + _number(b0))), loss)
    J0, J1 = _stated(text, r"J falls from ([\d.]+e-\d+) to ([\d.]+e-\d+) m²")
    assert _as_stated(float(rec.J[0, 0]), J0) and _as_stated(float(rec.J[-1, 0]), J1)
    # "climbs back to h ≈ 0": within the dither's own swing of h (|h| < 0.01 here)
    assert "climbs back to h ≈ 0" in text and abs(float(rec.h[-1, 0, 0])) < 0.01
    printed = capsys.readouterr().out
    assert "prad · safe · 2500 steps · stop: steps" in printed


def test_readme_states_the_test_command_ci_runs():
    """Section "Two commands": the test command is lint, format check, then pytest."""
    text = _section("Two commands")
    assert "ruff check . && ruff format --check . && pytest" in text


def test_readme_bad_input_claims_use_the_real_exit_codes():
    """Section "Bad input and failures" quotes exit codes and names: they are the CLI's."""
    cli = importlib.import_module("cbf_tune.cli.main")
    text = _section("Bad input and failures")
    assert "exits 2" in text and cli.EXIT_USAGE == 2
    assert "exit 1" in text and cli.EXIT_RUN_ERROR == 1
    assert "exit 130 or 143" in text  # 128 + SIGINT, 128 + SIGTERM
    for name in ("ParameterError", "ConfigError", "RecordError", "NonFiniteError", "ShapeError"):
        assert name in text
    assert "less than 1 % apart" in text
    from cbf_tune.core.params import MIN_FREQUENCY_SEPARATION

    assert MIN_FREQUENCY_SEPARATION == 0.01


def test_readme_choosing_gains_commands_and_numbers(tmp_path, monkeypatch, capsys):
    """Section "Choosing gains": its two model commands (taken from the README's first bash
    block) run as written, and give the margins, gains and steps the text states."""
    import numpy as np

    text = _section("Choosing gains")
    block = _stated(text, r"```bash\n(cbf-tune design steering [^\n]*)\n(cbf-tune run [^\n]*)\n```")
    monkeypatch.chdir(tmp_path)
    assert main(shlex.split(block[0])[1:]) == 0  # 0: every margin passes
    printed = capsys.readouterr().out
    rows = [r for r in printed.splitlines() if r.rstrip().endswith(("pass", "FAIL", "(binds)"))]
    (n_pass,) = _stated(text, r"all (\d+)\s+pass")
    assert len(rows) == int(n_pass) and not any("FAIL" in r for r in rows)
    (binds,) = [r for r in rows if "(binds)" in r]
    assert binds.startswith("separation ω_min/ω_n") and "≥ 3" in binds
    (steps_check,) = _stated(text, r"noise-free model reaches I_b ≤ −1\.75 mA in (\d+)\s+steps")
    assert (
        f"verified (the controller on the noise-free model): goal reached from 1/1 "
        f"starts, median {steps_check} steps" in printed
    )
    # the validation row: one start, other noise seeds, its interval and median
    n_val, v_lo, v_hi, v_med = _stated(
        text,
        _ws(
            r"its validation, (\d+) noise seeds, holds I_b ≤ −1\.75 mA to the end of \d+ "
            r"steps from step (\d+)–(\d+) \(median (\d+)\)"
        ),
    )
    assert "valid only near it" in printed and f"validation ({n_val} episodes" in printed
    assert f"median {v_med} steps, predicted interval {v_lo}–{v_hi}" in printed
    import tomllib

    es = tomllib.loads((tmp_path / "gains.toml").read_text())["es"]
    algo, a, k = _stated(text, r"algo `(\w+)`, a = ([\d.]+), k = ([\d.]+) in scaled")
    assert es["algo"] == algo and _as_stated(es["a"], a) and _as_stated(es["k"], k)
    assert main([*shlex.split(block[1])[1:], "--quiet"]) == 0
    rec = load_record(tmp_path / "runs" / "designed" / "record.nc")
    assert rec.config["plant_options"] == {}  # the plant's noise is on by default
    first, held, Ib, Ic = _stated(
        text,
        _ws(
            r"first has I_b\(θ̂\) ≤ −1\.75 mA at step (\d+), holds it from step (\d+) to the "
            r"end, and ends at I_b = (−[\d.]+) mA, h\(θ̂\) = −[\d.]+ \(I_c = (−[\d.]+) mA"
        ),
    )
    Ib_hat = rec.J_exact[:, 0]  # the model's I_b at θ̂ (J = I_b)
    Ic_hat = rec.h_exact[:, 0, 0] / 10.0 - 0.5  # h = 10 (0.5 + I_c)
    assert int(np.flatnonzero(Ib_hat <= -1.75)[0]) + 1 == int(first)
    from cbf_tune.design.validate import steps_to_goal

    assert steps_to_goal(rec.J_exact, -1.75).tolist() == [int(held)]
    assert _as_stated(Ib_hat[-1], Ib) and _as_stated(Ic_hat[-1], Ic)
