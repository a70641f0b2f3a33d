"""``cbf-tune design PLANT`` (from the model): the margin table, the ``[es]`` file it writes,
and ``cbf-tune run --config`` reading that file (issue 11). The probe path against the soft
IOC is in ``test_design_probe.py``."""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path

import pytest

from cbf_tune import load_record
from cbf_tune.cli.main import main
from cbf_tune.epics.testing import EXAMPLE_CONFIG

#: The design command quoted in the example machine config's comment (continuation lines
#: joined): the command a user reruns to re-derive the shipped gains.
_QUOTED = re.search(
    r"#\s+(cbf-tune design steering .*?--out \S+)",
    re.sub(r"\\\n#\s*", " ", EXAMPLE_CONFIG.read_text()),
).group(1)


def _design(argv: list[str], tmp_path: Path, capsys) -> tuple[int, str, dict]:
    out = tmp_path / "gains.toml"
    code = main([*argv, "--out", str(out)])
    text = capsys.readouterr().out
    return code, text, tomllib.loads(out.read_text())


def test_the_example_configs_quoted_command_rederives_its_gains(tmp_path, capsys):
    """The shipped gains are exactly what the quoted command writes (no hand edit)."""
    argv = shlex.split(_QUOTED)[1:]
    argv = argv[: argv.index("--out")]
    code, text, table = _design(argv, tmp_path, capsys)
    assert code == 0, text  # every margin passes
    shipped = tomllib.loads(EXAMPLE_CONFIG.read_text())
    assert table["es"] == shipped["es"]  # floats equal to the last digit
    assert table["scaling"] == shipped["scaling"]
    # the readable table: each margin with its value, its limit and pass/fail, one binds
    rows = [r for r in text.splitlines() if r.rstrip().endswith(("pass", "FAIL", "(binds)"))]
    assert len(rows) >= 10 and all("≤" in r or "≥" in r for r in rows)
    assert sum("(binds)" in r for r in rows) >= 1


def test_a_designed_file_runs_with_cbf_tune_run_config(tmp_path, capsys, monkeypatch):
    """``run --config gains.toml`` takes algo, gains and scaling from the file; the record
    stores the scales; the noise-free run reaches the design's goal I_b ≤ −1.75 mA."""
    monkeypatch.chdir(tmp_path)
    start = "--theta0=-0.1133,0.4966,0.2144"
    code, _, table = _design(
        ["design", "steering", start, "--goal", "-1.75", "--limit", "dip=0.5",
         "--limit", "h_floor=-1.75", "--limit", "omega_max=1.75"], tmp_path, capsys,
    )  # fmt: skip
    assert code == 0
    gains = str(tmp_path / "gains.toml")
    argv = ["run", "steering", "--config", gains, start, "--option", "noise=false",
            "--steps", "150", "--out", "designed", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    rec = load_record(tmp_path / "designed" / "record.nc")
    assert rec.config["algo"] == "compensated" and rec.meta["controller"] == "CompensatedSafeES"
    es = {k: v for k, v in table["es"].items() if k != "algo"}
    for k, v in es.items():
        assert rec.config["params"][k] == v, k
    assert rec.meta["scaling"] == table["scaling"]  # the scales are in the record
    # the design's own check says step 34 (noise-free); 150 is the budget
    assert (rec.J_exact[:, 0] <= -1.75).any(), rec.J_exact[-1]
    # --algo on the command line wins over the file's [es] algo
    argv2 = [*argv[:-5], "--steps", "5", "--algo", "safe", "--out", "as-safe", "--quiet"]
    assert main(argv2) == 0
    assert load_record(tmp_path / "as-safe" / "record.nc").meta["controller"] == "SafeES"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["design"], "name a plant"),
        (["design", "steering", "--config", "x.toml"], "--config is for a probe"),
        (["design", "--probe", "100"], "--probe N needs --config"),
        (["design", "steering", "--limit", "dipp=0.5"], "dip"),
        (["design", "steering", "--journal", "j.jsonl"], "for a probe"),
        (["design", "nosuchplant"], "nosuchplant"),
    ],
)
def test_bad_design_input_exits_2_before_anything_runs(argv, message, tmp_path, capsys):
    out = tmp_path / "g.toml"
    assert main([*argv, "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_design_refuses_to_overwrite_a_gain_file(tmp_path, capsys):
    out = tmp_path / "g.toml"
    out.write_text("# mine\n")
    assert main(["design", "quadratic", "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert out.read_text() == "# mine\n"
