"""Stop a machine run on SIGINT and SIGTERM alike, however the process was started.

Python turns SIGINT into :class:`KeyboardInterrupt` only if SIGINT was not ignored when
the interpreter started. A process started in the background by a non-interactive
shell (``cbf-tune tune ... &`` in a script, ``nohup``, many schedulers) begins with
SIGINT ignored, so ``kill -INT`` does nothing, and SIGTERM by default ends the process
at once without any ``finally``, hence without the rollback. :func:`stop_on_signals`
installs one explicit handler for both, so that either one raises
``KeyboardInterrupt("SIGINT")`` (or ``"SIGTERM"``) in the main thread, and
:meth:`~cbf_tune.epics.tuner.MachineTuner.run` stops and rolls back.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator, Sequence
from typing import Any

__all__ = ["stop_on_signals"]


@contextlib.contextmanager
def stop_on_signals(
    signals: Sequence[signal.Signals] = (signal.SIGINT, signal.SIGTERM),
) -> Iterator[None]:
    """Within the block, each of ``signals`` raises ``KeyboardInterrupt(<its name>)``.

    The previous handlers (an ignored SIGINT included) are put back on exit. Outside the
    main thread (where Python cannot install handlers) the block runs unchanged.

    Examples
    --------
    >>> with stop_on_signals():                       # doctest: +SKIP
    ...     result = tuner.run(steps=100)             # kill -INT / -TERM: rollback
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    old = {s: signal.signal(s, handler) for s in signals}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
