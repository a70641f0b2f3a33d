"""Serve the teaching page (``cbf-tune teach --serve``) with Panel's Bokeh server."""

from __future__ import annotations

import ipaddress
import logging
import webbrowser

from ..errors import CBFTuneError, ConfigError
from .lesson import Settings, compute

__all__ = ["TeachExtraMissingError", "serve"]

log = logging.getLogger(__name__)


class TeachExtraMissingError(CBFTuneError, ImportError):
    """The teaching page's packages (the ``teach`` extra) are not installed."""


def _is_loopback(address: str) -> bool:
    if address == "localhost":
        return True
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:
        return False


def _bokeh_server(app, *, address: str, port: int, loopback: bool):
    """Panel's Bokeh server for ``app`` on ``address:port``, not started yet."""
    from panel.io.server import get_server

    # a pattern without a port matches any port (bokeh.server.util.match_host)
    origins = [address, "localhost", "127.0.0.1"] if loopback else [address]
    try:
        return get_server(
            {"/": app},
            port=port,
            address=address,
            websocket_origin=origins,
            show=False,
            start=False,
            title="cbf-tune teach",
            location=False,
        )
    except OSError as exc:  # port taken, address not on this machine
        raise ConfigError(
            f"cannot listen on {address}:{port} ({exc}); choose another --port (0: any free "
            f"one) or --address"
        ) from exc


def serve(
    settings: Settings,
    *,
    address: str = "127.0.0.1",
    port: int = 0,
    open_browser: bool = True,
) -> None:
    """Serve the teaching page until interrupted (Ctrl-C).

    The first lesson is computed before the server starts, so a bad setting fails here, and
    every session starts from it. Prints ``serving the teaching page at URL`` once the port
    is bound (``port=0``: a free one), then opens it in the default browser unless
    ``open_browser`` is False.

    Parameters
    ----------
    settings : Settings
        The first lesson.
    address : str
        Interface to listen on; loopback by default. Another address exposes the page (and
        the CPU it runs on) to the network: it is logged as a warning.
    port : int
        TCP port (0: any free port).
    open_browser : bool
        Open the page in the default browser.

    Raises
    ------
    TeachExtraMissingError
        If Panel (the ``teach`` extra) is not installed.
    ConfigError
        If the address and port cannot be listened on.
    """
    try:
        import panel as pn

        from .page import TeachPage
    except ImportError as exc:
        raise TeachExtraMissingError(
            f"the teaching page needs the 'teach' extra ({exc.name or exc} is missing): "
            f"pip install 'cbf-tune[teach]'"
        ) from exc
    first = compute(settings)
    loopback = _is_loopback(address)
    if not loopback:
        log.warning("serving the teaching page on %s: reachable from the network", address)

    def app():
        # the Markdown panes typeset their $…$ with the MathJax that Bokeh bundles (the
        # server serves it: the page makes no request off this machine)
        pn.extension("mathjax")
        return TeachPage(settings, lesson=first).layout

    server = _bokeh_server(app, address=address, port=port, loopback=loopback)
    server.start()
    host = f"[{address}]" if ":" in address else address
    url = f"http://{host}:{server.port}/"
    print(f"serving the teaching page at {url} (Ctrl-C stops)", flush=True)
    if open_browser and not webbrowser.open(url):
        log.warning("no browser could be opened; open %s yourself", url)
    try:
        server.io_loop.start()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
