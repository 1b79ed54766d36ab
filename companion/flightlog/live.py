"""Live view: the Foxglove WebSocket server (foxglove-sdk) streaming a flight log's channels while the
run goes on. Open Foxglove, "Open connection", "Foxglove WebSocket", and give it `LiveView.url`.

The server serves the channels of one foxglove `Context`, the one a `FlightLogWriter` logs to, so the
file and the live view get the same messages. It binds 127.0.0.1 unless told otherwise, and it is
stopped by `stop()` or by leaving the `with` block (the SDK's stop returns once the server is down).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import foxglove
from foxglove.websocket import WebSocketServer

from companion.flightlog.schemas import FlightLogError

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"
# The sub-protocol foxglove-sdk 0.30's server accepts (it rejects the older "foxglove.websocket.v1").
SUBPROTOCOL = "foxglove.sdk.v1"


@dataclass
class LiveView:
    """A running Foxglove WebSocket server."""

    server: WebSocketServer
    host: str
    port: int
    """The port it listens on (the one the OS chose when started with port 0)."""
    _stopped: bool = field(default=False, init=False)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def stop(self) -> None:
        """Stop the server and drop its clients; idempotent."""
        if not self._stopped:
            self._stopped = True
            self.server.stop()
            log.info("live view on %s stopped", self.url)

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_live_view(
    context: foxglove.Context, port: int = 0, host: str = LOOPBACK, name: str = "ductedfan-arm"
) -> LiveView:
    """Serve the channels of `context` (e.g. `FlightLogWriter.context`) on ws://host:port; port 0 lets
    the OS pick a free port (see `LiveView.port`)."""
    if not 0 <= port <= 65535:
        raise ValueError(f"port must be in 0..65535, got {port}")
    try:
        server = foxglove.start_server(name=name, host=host, port=port, context=context)
    except RuntimeError as exc:  # the SDK's FoxgloveError for a busy port or an unknown address
        raise FlightLogError(f"cannot start the live view on {host}:{port}: {exc}") from None
    view = LiveView(server, host, server.port)
    log.info("live view on %s", view.url)
    return view
