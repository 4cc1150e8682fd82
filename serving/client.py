"""A client of the policy server, speaking the same protocol as openpi_client's
WebsocketClientPolicy: connect, read the metadata frame, then one binary request and one reply per
`infer`. A text reply is the server's one-line error and raises `PolicyRequestError`; a connection
that drops raises `PolicyConnectionLost` (the caller may connect again: a server that restarts, or
a network that blinks, is not the end of a run)."""

from __future__ import annotations

import time
from typing import Any

from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from serving import codec, protocol

CONNECT_BACKOFF_S = (0.2, 5.0)  # first and longest wait between two tries to connect


class PolicyServerError(RuntimeError):
    """The server answered with an error, refused the connection, or went away."""


class PolicyRequestError(PolicyServerError):
    """The server answered this request with an error (text frame) and is still there."""


class PolicyConnectionLost(PolicyServerError):
    """The connection dropped without an answer; the server may accept a new one."""


class PolicyClient:
    """`PolicyClient(url)` waits up to `connect_timeout_s` for the server to accept, then holds one
    connection: `.metadata` is the server's metadata map, `.infer(obs)` returns the reply map."""

    def __init__(self, url: str, api_key: str | None = None, connect_timeout_s: float = 60.0, reply_timeout_s: float | None = 300.0):
        self.url = url if url.startswith(("ws://", "wss://")) else f"ws://{url}"
        self.reply_timeout_s = reply_timeout_s
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self._ws = self._connect(headers, connect_timeout_s)
        try:
            first = self._receive()
        except PolicyServerError:
            self.close()
            raise
        if isinstance(first, str):
            self.close()
            raise PolicyServerError(f"{self.url}: {first}")
        self.metadata: dict[str, Any] = codec.unpackb(first)

    def _connect(self, headers: dict | None, timeout_s: float) -> ClientConnection:
        if not timeout_s >= 0:  # NaN too: a deadline never reached would retry forever
            raise ValueError(f"connect_timeout_s must be a number of seconds >= 0; got {timeout_s}")
        deadline = time.monotonic() + timeout_s
        wait, longest = CONNECT_BACKOFF_S
        while True:
            try:
                # Entered as a context manager (websockets 17.1 deprecates holding a bare connect());
                # close() ends it.
                return connect(
                    self.url,
                    additional_headers=headers,
                    compression=None,
                    max_size=None,
                    open_timeout=10,
                    ping_interval=protocol.PING_INTERVAL_S,
                    ping_timeout=protocol.PING_TIMEOUT_S,
                ).__enter__()
            except InvalidStatus as exc:  # the server answered and said no (e.g. 401): final
                raise PolicyServerError(f"{self.url} refused the connection: HTTP {exc.response.status_code}") from None
            # ConnectionClosed: a server dying mid-handshake resets the socket; like one not yet up, try again.
            except (OSError, TimeoutError, InvalidHandshake, ConnectionClosed) as exc:
                if time.monotonic() >= deadline:
                    raise PolicyServerError(f"no policy server at {self.url} after {timeout_s:.0f} s ({type(exc).__name__})") from None
                time.sleep(min(wait, max(0.0, deadline - time.monotonic())))
                wait = min(2 * wait, longest)

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        try:
            self._ws.send(codec.packb(observation))
        except ConnectionClosed as exc:
            raise self._lost(exc) from None
        reply = self._receive()
        if isinstance(reply, str):
            raise PolicyRequestError(reply)
        return codec.unpackb(reply)

    def _receive(self) -> str | bytes:
        """The next frame; a connection that drops before it (the metadata frame too: a server
        dying as it accepted) is PolicyConnectionLost, not a failure of whatever was being run."""
        try:
            return self._ws.recv(timeout=self.reply_timeout_s)
        except ConnectionClosed as exc:
            raise self._lost(exc) from None
        except TimeoutError:
            raise PolicyServerError(f"the policy server at {self.url} sent no reply within {self.reply_timeout_s} s") from None

    def _lost(self, exc: ConnectionClosed) -> PolicyConnectionLost:
        code = exc.rcvd.code if exc.rcvd else "no close frame"
        return PolicyConnectionLost(f"the policy server at {self.url} closed the connection ({code})")

    def close(self) -> None:
        self._ws.close()  # websockets' close() already ignores a connection the server dropped

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
