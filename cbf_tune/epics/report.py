"""The human summary of a machine run (``cbf-tune tune`` prints it at the end).

:func:`summarize` reads only the record (a journal loaded by
:func:`cbf_tune.load_record`), so it also summarizes an old or a killed run. Every line
says what its numbers are: J as averages over the first and the last steps (each step's
J is itself the mean of ``n_average`` readings), the step of the lowest h and of the hard
floor, held attempts and in how many steps, what an overrun is, and what the rollback
did to the tuning (and how to keep it).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["stats", "summarize"]

#: Steps averaged at each end of the run for the J line (fewer in a short run).
ENDS = 10


def stats(x: list[float]) -> dict[str, float] | None:
    """Median, 95th percentile and maximum of ``x`` (None if empty)."""
    if not x:
        return None
    a = np.asarray(x, dtype=float)
    return {
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
    }


def _unit(result: Any, name: str) -> str:
    u = result.units.get(name, "")
    return f" [{u}]" if u and u != "1" else ""


def _fmt(x: Any) -> str:
    return str(np.round(np.asarray(x, dtype=float), 6).tolist())


def _stop_line(result: Any, meta: Mapping[str, Any]) -> str:
    n, req = result.n_steps, meta.get("steps_requested")
    head = f"steps: {n}" + (f" of {req}" if req else "") + f" · stop: {result.stop_reason}"
    if result.stop_reason == "steps":
        return head + " (all steps done)"
    err, k = meta.get("error"), meta.get("stop_step")
    if k is None:
        return head + (f" ({err})" if err else "")
    err = re.sub(rf"^(safety violation at )?step {k}: ", "", str(err or ""))
    if result.stop_reason == "h_floor":
        return head + f" — the hard floor was hit at step {k} (recorded): {err}"
    return head + f" — during step {k} (not recorded): {err}"


def _j_line(result: Any, n_average: Any) -> str:
    J, n = result.J[:, 0], result.n_steps
    unit = _unit(result, "J")
    if n < 2:
        return f"J{unit}: {J[0]:.4g} (one step)"
    w = min(ENDS, n // 2)
    each = f"; each step's J is the mean of n_average = {n_average} readings" if n_average else ""
    return (
        f"J{unit}: {np.nanmean(J[:w]):.4g} -> {np.nanmean(J[-w:]):.4g} (mean over the first "
        f"{w} and the last {w} of {n} steps{each})"
    )


def _h_line(result: Any, h_floor: Any) -> str:
    h = result.h[:, 0, :]  # (N, m)
    unit = _unit(result, "h")
    k, j = np.unravel_index(np.nanargmin(h), h.shape)
    name = result.constraint_names[j]
    w = min(ENDS, result.n_steps)
    last = np.nanmean(h[-w:], axis=0)
    last_s = f"{last[0]:.4g}" if last.size == 1 else _fmt(last)
    out = f"h{unit}: lowest {h[k, j]:.4g} ({name}) at step {k} · mean of the last {w} steps "
    out += last_s
    if h_floor is not None and np.isfinite(h_floor):
        below = np.flatnonzero((h < h_floor).any(axis=1))
        hit = f"hit at step {below[0]}" if below.size else "never reached"
        out += f" · hard floor h_floor = {h_floor:g}: {hit}"
    return out


def _holds_line(meta: Mapping[str, Any]) -> str:
    held = [e for e in meta.get("events", []) if e.get("event") == "hold"]
    if not held:
        return "held attempts: none (no bad reading)"
    steps = {e.get("step") for e in held}
    return (
        f"held attempts: {len(held)} in {len(steps)} step(s) (a NaN, INVALID, stale or "
        f"disconnected reading is collected again without writing; the journal's hold "
        f"events say why)"
    )


def _overruns_line(result: Any, meta: Mapping[str, Any], dt: Any) -> str:
    if "overruns" not in meta:
        return "overruns: unknown (the run did not finish: its journal has no footer)"
    over = int(meta.get("overruns", 0) or 0)
    work = meta.get("step_work_s") or {}
    dt_s = f"dt = {dt:g} s" if dt else "dt"
    if not over:
        return f"overruns: none (every step started on its {dt_s} grid)"
    out = (
        f"overruns: {over} of {result.n_steps} steps started late, because the step before "
        f"took longer than {dt_s}"
    )
    if work:
        out += (
            f" (work of a step: write, readback, settle, readings and controller: median "
            f"{work['median']:.3g} s, p95 {work['p95']:.3g} s)"
        )
    out += "; each restarts the step grid, so those steps are more than dt apart"
    wall = meta.get("wall_time_s")
    if wall and dt:
        n = result.n_steps
        out += f" (wall time {wall:.4g} s against {n}·dt = {n * dt:.4g} s)"
    return out


def _rollback_line(result: Any, meta: Mapping[str, Any], journal: str) -> list[str]:
    rb = str(meta.get("rollback", "unknown"))
    report = meta.get("rollback_report") or {}
    restore = f"cbf-tune restore --journal {journal}"
    final = result.theta_hat_final[0] if result.theta_hat_final is not None else None
    keep = "to keep a tuned result, run with --no-rollback or set [machine] rollback = false"
    if meta.get("dry_run"):
        return ["rollback: none needed (dry run: nothing was written)"]
    if "rollback" not in meta:
        return [
            "rollback: none: the run did not finish (killed?), so the setpoints may be where "
            f"its last step put them; {restore} ramps them back to the start"
        ]
    if rb.startswith("ok (") or rb == "disabled (nothing was written)":
        return [f"rollback: none needed (nothing was written); {keep}"]
    if rb == "ok":
        return [
            f"rollback: done: the parameters are back at their start values "
            f"{_fmt(report.get('target', []))}, so this run's tuning was undone (θ̂ at the "
            f"end: {_fmt(final)}); {keep}"
        ]
    if rb == "disabled":
        last = result.theta[-1, 0] if result.n_steps else None
        return [
            f"rollback: disabled: the parameters were left at the last written values "
            f"{_fmt(last)} (θ̂ {_fmt(final)}); {restore} ramps them back to the start"
        ]
    lines = [f"rollback: {rb}"]
    if meta.get("set_by_hand"):
        lines.append(f"SET BY HAND: {meta['set_by_hand']}; or, once the machine answers: {restore}")
    return lines


def summarize(result: Any, *, journal: str | os.PathLike | None = None) -> str:
    """A short human summary of a machine run's record (module docstring).

    Parameters
    ----------
    result : RunResult
        A machine run's record (``load_record(journal)``).
    journal : path-like, optional
        Its journal, named in the ``cbf-tune restore`` hints (default ``J``).
    """
    meta: Mapping[str, Any] = result.meta
    cfg = result.config
    machine = cfg.get("machine", {})
    lines = [_stop_line(result, meta)]
    if result.n_steps:
        lines.append(_j_line(result, machine.get("n_average")))
        lines.append(_h_line(result, cfg.get("objective", {}).get("h_floor")))
    lines.append(_holds_line(meta))
    lines.append(_overruns_line(result, meta, cfg.get("es", {}).get("dt")))
    lines += _rollback_line(result, meta, str(journal) if journal is not None else "J")
    return "\n".join(lines)
