"""Run records that are damaged or not what they claim: refused with a RecordError naming
the file (and the journal line), never loaded with changed content (issue 10, item 9)."""

import json

import numpy as np
import pytest
import xarray as xr

from cbf_tune import RunConfig, load_record, run
from cbf_tune.cli.main import main
from cbf_tune.errors import RecordError
from cbf_tune.runs.journal import JournalWriter
from cbf_tune.runs.schema import FORMAT_VERSION, STEP_ARRAYS


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    res = run(RunConfig(plant="quadratic", steps=40, episodes=2, start="random"), progress=False)
    path = res.save(tmp_path_factory.mktemp("rec") / "rec.nc")
    return res, path


def _rewrite(path, out, change):
    """A copy of the NetCDF record at ``path`` with ``change(ds)`` applied, at ``out``."""
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        ds = change(ds.load())
        ds.to_netcdf(out, engine="h5netcdf")
    return out


def _same(a, b) -> None:
    """Every array, name and mapping of two records equal (NaN equals NaN)."""
    for name in ("t", *STEP_ARRAYS, "theta_hat_final"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=name)
    assert a.signals.keys() == b.signals.keys()
    for k in a.signals:
        np.testing.assert_array_equal(a.signals[k], b.signals[k])
    assert (a.config, a.meta, a.units) == (b.config, b.meta, b.units)
    assert (a.knob_names, a.constraint_names) == (b.knob_names, b.constraint_names)


def test_saved_record_carries_version_and_checksum(record):
    res, path = record
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        assert ds.attrs["format_version"] == FORMAT_VERSION == 2
        assert ds.attrs["checksum"].startswith("crc32:")
    _same(load_record(path), res)


@pytest.mark.parametrize("version", [0, 3, 99, "abc", 2.5, None], ids=repr)
def test_unknown_format_version_is_refused(record, tmp_path, version):
    def change(ds):
        if version is None:
            del ds.attrs["format_version"]
        else:
            ds.attrs["format_version"] = version
        return ds

    bad = _rewrite(record[1], tmp_path / "v.nc", change)
    with pytest.raises(RecordError, match="format_version") as exc:
        load_record(bad)
    assert str(bad) in str(exc.value)
    if version == 99:
        assert "upgrade cbf_tune" in str(exc.value)


def test_version_1_record_loads_without_checksum(record, tmp_path):
    """A record of the previous format (no checksum, no nonfinite) still loads."""

    def change(ds):
        ds.attrs["format_version"] = 1
        del ds.attrs["checksum"]
        return ds.drop_vars("nonfinite")

    back = load_record(_rewrite(record[1], tmp_path / "v1.nc", change))
    np.testing.assert_array_equal(back.theta, record[0].theta)
    assert back.nonfinite.shape == back.J.shape and not back.nonfinite.any()


@pytest.mark.parametrize("name", ["G_h", "t", "filter_status", "theta_hat_final", "nonfinite"])
def test_missing_variable_is_refused(record, tmp_path, name, capsys):
    bad = _rewrite(record[1], tmp_path / "m.nc", lambda ds: ds.drop_vars(name))
    with pytest.raises(RecordError, match=f"lacks the variable.*{name}"):
        load_record(bad)
    assert main(["plot", str(bad), "--out", str(tmp_path / "fig")]) == 2  # was a traceback
    assert name in capsys.readouterr().err


def test_edited_content_fails_the_checksum(record, tmp_path):
    def change(ds):
        ds["theta"][3, 0, 1] = ds["theta"][3, 0, 1] + 1e-9
        return ds

    with pytest.raises(RecordError, match="checksum"):
        load_record(_rewrite(record[1], tmp_path / "e.nc", change))
    for key, val in (("config_json", json.dumps({"plant": "prad"})), ("units_json", "{}")):

        def edit(ds, key=key, val=val):
            ds.attrs[key] = val
            return ds

        with pytest.raises(RecordError, match="checksum"):
            load_record(_rewrite(record[1], tmp_path / f"{key}.nc", edit))


def _flip_and_load(record, tmp_path, positions):
    """Flip (XOR 0xFF) one byte at each position; return the positions that were refused
    and those that loaded with changed content (which must be none)."""
    res, path = record
    data = path.read_bytes()
    refused, silent = [], []
    for pos in positions:
        bad = bytearray(data)
        bad[pos] ^= 0xFF
        p = tmp_path / "flip.nc"
        p.write_bytes(bytes(bad))
        try:
            back = load_record(p)
        except RecordError:
            refused.append(pos)
            continue
        try:
            _same(back, res)
        except AssertionError:
            silent.append(pos)
    return refused, silent


# a flipped byte can make HDF5 fail while closing the file: noise, not a result
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_byte_flips_never_load_changed_content(record, tmp_path):
    """On main, 35 of 285 single-byte flips of a record loaded silently with t and θ
    changed. Now every flip is refused or changes nothing (e.g. unused file space):
    30 flips in the bytes of t and θ (all must be refused) and 30 anywhere."""
    res, path = record
    data = path.read_bytes()
    rng = np.random.default_rng(0)
    in_data = []
    for arr in (res.t, res.theta):
        start = data.find(np.ascontiguousarray(arr).tobytes())
        assert start > 0  # stored contiguously, uncompressed
        in_data += rng.integers(start, start + arr.nbytes, 15).tolist()
    anywhere = rng.integers(0, len(data), 30).tolist()
    refused, silent = _flip_and_load(record, tmp_path, in_data + anywhere)
    assert silent == []
    assert set(in_data) <= set(refused)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_byte_flips_across_the_whole_file(record, tmp_path):
    """600 flips spread evenly over the file: none loads changed content."""
    n = len(record[1].read_bytes())
    refused, silent = _flip_and_load(record, tmp_path, np.linspace(0, n - 1, 600).astype(int))
    assert silent == [] and len(refused) > 0


# --------------------------------------------------------------------- journals
HEADER = {"config": {"plant": "x"}, "knob": ["a", "b"], "constraint": ["h"]}


def _journal(tmp_path, lines=(), header=HEADER):
    path = tmp_path / "run.jsonl"
    w = JournalWriter(path, header, fsync=False, overwrite=True)
    for i in range(3):
        w.append({"t": 0.1 * i, "theta": [i, i], "J": float(i), "h": [1.0]})
    w.close(stop_reason="steps")
    text = path.read_bytes()
    return path, text


@pytest.mark.parametrize(
    "mutate, where, what",
    [
        (lambda t: t.replace(b'"knob":["a","b"],', b""), ":1:", "knob"),
        (lambda t: t.replace(b'"knob":["a","b"]', b'"knob":"ab"'), ":1:", "knob"),
        (lambda t: t.replace(b'"J":1.0', b'"J":"abc"'), ":3:", "'J' = 'abc'"),
        (lambda t: t.replace(b'"J":2.0', b'"J":true'), ":4:", "'J' = True"),
        (lambda t: t.replace(b'"theta":[1,1]', b'"theta":[1]'), ":3:", "theta"),
        (lambda t: t.replace(b'"t":0.2', b'"t":[1,2]'), ":4:", "'t'"),
        (lambda t: t.replace(b'"J":0.0', b'"J":0.0\xff\xfe'), ":2:", "not a journal line"),
        (
            lambda t: t.replace(b'{"kind":"step","t":0.1', b'[{"kind":"step","t":0.1') + b"]",
            ":3:",
            "",
        ),
        (lambda t: t.replace(b'{"kind":"step","t":0.2,', b'{"t":0.2,'), ":4:", "kind"),
        (
            lambda t: t.replace(b'"format_version":2', b'"format_version":7'),
            ":1:",
            "format_version",
        ),
        (lambda t: t.replace(b'"kind":"header"', b'"kind":"event"'), ":1:", "before the header"),
    ],
    ids=[
        "no knob",
        "knob a string",
        "J a string",
        "J a bool",
        "theta too short",
        "t a list",
        "binary",
        "not an object",
        "no kind",
        "version",
        "no header",
    ],
)
def test_malformed_journal_names_the_line(tmp_path, mutate, where, what, capsys):
    path, text = _journal(tmp_path)
    bad = mutate(text)
    assert bad != text
    path.write_bytes(bad)
    with pytest.raises(RecordError) as exc:
        load_record(path)
    msg = str(exc.value)
    assert f"{path}{where}" in msg and what in msg, msg
    assert main(["plot", str(path)]) == 2  # one line, no traceback
    assert "Traceback" not in capsys.readouterr().err


def test_binary_file_is_not_a_journal(tmp_path):
    path = tmp_path / "x.jsonl"
    path.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(RecordError, match=r"x\.jsonl:1: not a journal line"):
        load_record(path)


def test_good_journal_and_torn_tail_still_load(tmp_path):
    path, text = _journal(tmp_path)
    res = load_record(path)
    assert res.n_steps == 3 and res.stop_reason == "steps"
    np.testing.assert_array_equal(res.J[:, 0], [0.0, 1.0, 2.0])
    cut = text[: text.rindex(b'{"kind":"footer"')] + b'{"kind":"step","t":0.3,"the'
    path.write_bytes(cut)
    res = load_record(path)
    assert (
        res.n_steps == 3
        and res.meta["torn_tail"]
        and res.stop_reason == "unfinished"
        and "did not finish" in res.stop_detail
    )
