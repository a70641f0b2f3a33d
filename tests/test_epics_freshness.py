"""Readings are attributed to the setting the IOC measured them at: with ``[machine]
after_readback`` (the default) a sample the IOC took before the readback confirmed the
write does not count, even when it is delivered after the readback (as when a scan of the
soft IOC that began before the put finishes posting after it). No IOC is started: the
client's monitors are fed samples by hand, in the order a loaded host delivers them."""

from __future__ import annotations

import threading
import types

import numpy as np
import pytest

from cbf_tune.epics import parse_config
from cbf_tune.epics.client import Machine
from cbf_tune.epics.readings import _Monitor
from cbf_tune.epics.testing import steering_config


def _resp(value: float, timestamp: float) -> types.SimpleNamespace:
    md = types.SimpleNamespace(severity=0, status=0, timestamp=timestamp)
    return types.SimpleNamespace(data=[value], metadata=md)


def _machine(after_readback: bool) -> Machine:
    cfg = parse_config(steering_config(after_readback=after_readback, n_average=1))
    m = Machine(cfg)
    m._ctx = object()  # "connected": measure() reads only the monitors below
    m._meas_mon = [_Monitor(s.name, s.pv, m._cond) for s in cfg.measurements]
    m._rb_mon = [_Monitor(p.name, p.readback, m._cond) for p in cfg.parameters]
    for mon in (*m._meas_mon, *m._rb_mon):
        mon.connected = True
    return m


@pytest.mark.parametrize("after_readback", [True, False])
def test_a_sample_taken_before_the_readback_does_not_count(after_readback):
    m = _machine(after_readback)
    target = np.zeros(len(m._rb_mon))
    for mon in m._rb_mon:  # the readbacks confirm the write at IOC time 100
        mon.on_sample(None, _resp(0.0, 100.0))
    m.verify_readback(target)

    # delivered after the readback: first a sample of the old setting (taken at 99.9),
    # then one of the new (100.1), for every measurement
    def deliver() -> None:
        with m._cond:  # once measure() collects (it waits on this condition, unnotified)
            while not all(mon.collect is not None for mon in m._meas_mon):
                m._cond.wait(0.01)
        for ts, v in ((99.9, 1.0), (100.1, 2.0)):
            for mon in m._meas_mon:
                mon.on_sample(None, _resp(v, ts))

    feeder = threading.Thread(target=deliver)
    feeder.start()
    try:
        meas = m.measure()
    finally:
        feeder.join(10)
    used = {r.timestamp for r in meas.readings}
    # after_readback: only the new setting's sample; without it the first delivered
    # (an old-setting sample taken before the write) is the one used
    assert used == ({100.1} if after_readback else {99.9}), meas.readings


def test_after_readback_is_a_boolean_key():
    from cbf_tune.errors import ConfigError

    with pytest.raises(ConfigError, match="after_readback must be true or false"):
        parse_config(steering_config(after_readback="yes"))
