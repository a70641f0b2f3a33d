"""The PVAccess side without a server: an NTScalar read as the CA response the Machine
checks (severity, status, IOC timestamp, drive limits), and NTEnum choices."""

from __future__ import annotations

import pytest

from cbf_tune.epics.readings import INVALID, MAJOR

p4p_nt = pytest.importorskip("p4p.nt")


def _scalar(value, **fields):
    nt = p4p_nt.NTScalar("d", display=True, control=True, form=True)
    return nt.wrap({"value": value, **fields}, timestamp=(1798000000, 250_000_000))


def test_an_ntscalar_reads_as_the_ca_response_the_machine_checks():
    from cbf_tune.epics.pva_client import pva_response

    r = pva_response(_scalar(-1.25, **{"control.limitLow": -1.0, "control.limitHigh": 1.0}))
    assert r.data == (-1.25,)
    md = r.metadata
    # the IOC's timestamp, seconds + nanoseconds (0.25 s is exact in binary)
    assert md.timestamp == 1798000000.25
    assert (md.severity, md.status) == (0, 0)
    assert (md.lower_ctrl_limit, md.upper_ctrl_limit) == (-1.0, 1.0)
    # an alarm: the severity as is; the condition named in alarm.message as CA's status
    # code (LOLO = 5, READ = 1), what the CA client would have read
    md = pva_response(_scalar(0.0, **{"alarm.severity": MAJOR, "alarm.message": "LOLO"})).metadata
    assert (md.severity, md.status, md.message) == (MAJOR, 5, "LOLO")
    md = pva_response(
        _scalar(0.0, **{"alarm.severity": INVALID, "alarm.status": 1, "alarm.message": "READ"})
    ).metadata
    assert (md.severity, md.status) == (INVALID, 1)
    # a message that names no CA condition keeps PVA's own alarm.status (its source)
    md = pva_response(_scalar(0.0, **{"alarm.status": 3, "alarm.message": "ramp"})).metadata
    assert md.status == 3
    # no control limits set: equal limits, "none" as over CA
    md = pva_response(_scalar(0.5)).metadata
    assert md.lower_ctrl_limit == md.upper_ctrl_limit == 0.0


def test_an_ntenum_reads_as_its_choice():
    from cbf_tune.epics.ioc import FAULTS
    from cbf_tune.epics.pva_client import pva_response

    v = p4p_nt.NTEnum().wrap({"index": 2, "choices": list(FAULTS)})
    assert pva_response(v).data == ("stale",)
