r"""A Badger environment for the steering soft IOC, on cbf_tune's machine safety layer.

:class:`SteeringEnvironment` is a Badger ``Environment`` (Badger 1.6,
``badger.environment``) whose variables are the three LEBT steerers of ``cbf-tune ioc
steering`` (``TBSM402P01``, ``TBSM502P01``, ``TBSM602P01``) and whose observables are the
two currents ``I_b`` and ``I_c`` [mA] and the config's safety metric ``h``. It talks to
the IOC through :class:`~cbf_tune.epics.client.Machine`, so every Badger step gets the
operator safeties of ``cbf-tune tune``:

* ``set_variables`` checks the whole setting before anything is written (finite, inside
  the config's bounds, each change within ``max_step`` of the setting now), writes every
  setpoint with put completion and waits for the readbacks to agree; a refused setting
  raises :class:`~cbf_tune.errors.MachineSafetyError` and nothing is written;
* ``get_observables`` collects ``n_average`` fresh readings (newer IOC timestamps than
  the readback that confirmed the write), holds and retries NaN / INVALID / stale /
  disconnected readings ``max_retries`` times, and raises on MAJOR severity of a safety
  signal (:class:`~cbf_tune.errors.SafetyViolationError`) or on readings that stay bad:
  Badger's run loop then ends the run;
* :meth:`SteeringEnvironment.restore` ramps the steerers back to the values found at
  connection, in increments within ``max_step`` (Badger has no rollback of its own).

The PVs, bounds, step limits, timeouts and ``h`` come from a machine config (default the
shipped ``cbf_tune/epics/examples/steering.toml``; its ``[es]`` table is not used: the
routine's generator, e.g. ``cbf_tune_safe_es``, proposes the settings). ``protocol`` and
``machine`` override its ``[machine] protocol`` and other ``[machine]`` keys.
"""

from __future__ import annotations

import logging
import tomllib
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from badger import environment
from pydantic import Field, PrivateAttr

from ..epics.client import Machine
from ..epics.config import MachineConfig, parse_config
from ..epics.readings import RollbackReport
from ..epics.testing import EXAMPLE_CONFIG, STEERING_KNOBS
from ..errors import ConfigError

__all__ = ["SteeringEnvironment"]

log = logging.getLogger(__name__)


class SteeringEnvironment(environment.Environment):
    """The steering soft IOC as a Badger environment (module docstring).

    Parameters
    ----------
    config : str
        Path of the machine config (TOML) with the steerers as ``[[parameter]]`` tables,
        ``I_b`` and ``I_c`` as ``[[measurement]]`` tables and one ``h``.
    protocol : {"", "ca", "pva"}
        Override of ``[machine] protocol`` ("": the config's).
    machine : dict
        Overrides of other ``[machine]`` keys (``n_average``, ``settle``, ``prefix``, ...).
    """

    name: ClassVar[str] = "cbf_tune_steering"
    variables: ClassVar[dict[str, list[float]]] = {k: [-1.0, 1.0] for k in STEERING_KNOBS}
    observables: ClassVar[list[str]] = ["I_b", "I_c", "h"]

    config: str = Field(str(EXAMPLE_CONFIG), description="machine config (TOML)")
    protocol: Literal["", "ca", "pva"] = Field("", description="'' (the config's), ca, pva")
    machine: dict[str, Any] = Field({}, description="overrides of [machine] keys")

    _cfg: MachineConfig | None = PrivateAttr(None)
    _machine: Machine | None = PrivateAttr(None)

    # ---------------------------------------------------------------- config
    def machine_config(self) -> MachineConfig:
        """The validated machine config (read once; no PV is touched)."""
        if self._cfg is None:
            path = Path(self.config)
            try:
                with open(path, "rb") as f:
                    raw = tomllib.load(f)
            except (OSError, tomllib.TOMLDecodeError) as exc:
                raise ConfigError(f"cannot read the environment's config {path}: {exc}") from exc
            over = dict(self.machine)
            if self.protocol:
                over["protocol"] = self.protocol
            raw["machine"] = {**raw.get("machine", {}), **over}
            cfg = parse_config(raw, source=str(path))
            names = set(cfg.knob_names)
            if names != set(self.variables):
                raise ConfigError(
                    f"{path}: the parameters {sorted(names)} are not the environment's "
                    f"variables {sorted(self.variables)}"
                )
            meas = {m.name for m in cfg.measurements}
            if not {"I_b", "I_c"} <= meas or len(cfg.h) != 1:
                raise ConfigError(f"{path}: needs measurements I_b and I_c and one h")
            self._cfg = cfg
        return self._cfg

    def connect(self) -> Machine:
        """The connected :class:`Machine` (connects at first use; nothing is written)."""
        if self._machine is None:
            m = Machine(self.machine_config())
            m.connect()
            self._machine = m
        return self._machine

    def close(self) -> None:
        """Disconnect (idempotent); :meth:`restore` first to put the steerers back."""
        m, self._machine = self._machine, None
        if m is not None:
            m.close()

    # ----------------------------------------------------------- Badger API
    def get_bounds(self, variable_names: list[str]) -> dict[str, list[float]]:
        """The config's bounds of ``variable_names`` (no connection needed)."""
        cfg = self.machine_config()
        bounds = {p.name: [p.lower, p.upper] for p in cfg.parameters}
        return {n: bounds[n] for n in variable_names}

    def get_variables(self, variable_names: list[str]) -> dict[str, float]:
        """The setpoints now (read from the IOC)."""
        m = self.connect()
        now = dict(zip(m.config.knob_names, m.read_setpoints().tolist()))
        return {n: now[n] for n in variable_names}

    def set_variables(self, variable_inputs: dict[str, float]) -> None:
        """Check, write with put completion, verify the readbacks, settle (module docstring).

        Variables not given keep their last written value; the step limit is checked
        against the last written setting (at first, the setting found at connection).
        """
        m = self.connect()
        names = m.config.knob_names
        unknown = set(variable_inputs) - set(names)
        if unknown:
            raise ConfigError(f"unknown variables {sorted(unknown)}; the knobs are {names}")
        prev = m.last_written if m.last_written is not None else m.initial
        assert prev is not None  # set by connect()
        theta = np.array(
            [float(variable_inputs.get(n, prev[i])) for i, n in enumerate(names)], dtype=float
        )
        m.write(theta, previous=prev)
        settle = m.config.machine.settle
        if settle > 0:
            import time

            time.sleep(settle)

    def get_observables(self, observable_names: list[str]) -> dict[str, float]:
        """Fresh averaged readings of I_b and I_c, and h (held and retried when bad)."""
        m = self.connect()
        meas = m.acquire()
        out = dict(meas.values)
        out.update(zip(m.config.h_names, meas.h.tolist()))
        if "h" not in out:
            out["h"] = float(meas.h[0])
        return {n: float(out[n]) for n in observable_names}

    def get_system_states(self) -> dict[str, Any]:
        """The setting found at connection (what :meth:`restore` returns to)."""
        m = self.connect()
        assert m.initial is not None
        return {"initial": dict(zip(m.config.knob_names, m.initial.tolist()))}

    def restore(self, *, pause: float = 0.0) -> RollbackReport:
        """Ramp the steerers back to the values found at connection (within max_step)."""
        m = self.connect()
        rep = m.restore(pause=pause)
        log.info("restore: %s", rep)
        return rep
