"""The policy server: openpi's websocket protocol (docs/design.md, "Facts the code relies on") over
`websockets`, with dynamic batching.

Serves any policy object with
    .metadata                                  dict with at least cameras, state_dim, action_dim, action_horizon
    .infer_batch(observations, noise_seeds)    list of reply maps (each with "actions"), one per observation
or, instead of infer_batch, `.infer(observation)` -> one reply map (called once per observation of a
batch; the noise seed is then not used). trainer/inference.py's TrainedPolicy has both. Per connection:

- on connect, one binary frame: msgpack of the metadata (protocol.wire_metadata);
- per binary request frame (a msgpack map of observation keys, serving/protocol.py): one binary
  reply, the policy's map plus `server_timing` (infer_ms: the forward pass of the batch the request
  ran in, batch_size, queue_ms: waiting for the batch to start, prev_total_ms: the previous request
  of this connection, receive to send, as openpi reports it);
- a request that fails (not msgpack, not a map, a missing key, wrong dtype or shape, a non-rigid
  pose, a non-finite state, a text frame, non-finite actions from the policy, too many bytes in
  flight) gets one text frame `error: ...` (one line) and the
  connection STAYS OPEN for the next request (openpi closes it with 1011; its client raises on the
  text frame either way). A message over the size limit is refused by websockets itself: the
  connection is closed with code 1009, since the frame is never read.

HTTP: `GET /healthz` answers 200 while the server runs (the policy is loaded before it listens).
With an API key, a connection without the header `Authorization: Api-Key KEY` is refused with 401.
Keepalive pings never close a connection whose peer answers late (serving/protocol.py, PING_TIMEOUT_S).
Binds 127.0.0.1 unless told otherwise; never unpickles (serving/codec.py).

Memory: the requests received and not yet answered, over all connections, may hold at most
`max_inflight_bytes`; one beyond it is answered `error: server busy ...` at once (one request is
always admitted, so a lone large request is never refused by this bound).

Dynamic batching: requests go into one queue; a batcher takes the first, then whatever arrives
within `batch_window_ms` (up to `max_batch`), and runs them as one `infer_batch` call in a single
worker thread, so the event loop keeps reading and answering while the device works. Requests that
arrive during a forward pass wait for the next batch. `max_batch=1` turns batching off.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import logging
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http import HTTPStatus
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from cache_schemas.errors import G3VLAError
from cache_schemas.observation import Observation
from serving import codec, protocol

log = logging.getLogger("g3vla.serve")
DEFAULT_MAX_MESSAGE_BYTES = 32 * 2**20  # two 1024 px cameras with room to spare
DEFAULT_MAX_INFLIGHT_BYTES = 8 * DEFAULT_MAX_MESSAGE_BYTES


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000  # 0: any free port (the bound one is passed to `on_ready`)
    api_key: str | None = None
    batch_window_ms: float = 5.0
    max_batch: int = 16
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    max_inflight_bytes: int = DEFAULT_MAX_INFLIGHT_BYTES  # requests received and not yet answered, all connections


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if isinstance(exc, G3VLAError | codec.CodecError) else f"{type(exc).__name__}: {text}"


@dataclass
class _Pending:
    observation: Observation
    noise_seed: int | None
    future: asyncio.Future
    queued_at: float = field(default_factory=time.perf_counter)


class Batcher:
    """Runs queued requests through the policy in batches, in one worker thread."""

    def __init__(self, policy: Any, window_ms: float, max_batch: int):
        self.window_s, self.max_batch = window_ms / 1000.0, max(1, int(max_batch))
        self.queue: asyncio.Queue[_Pending] = asyncio.Queue()
        self.executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        self.infer_batch = getattr(policy, "infer_batch", None) or (lambda observations, _seeds: [policy.infer(o) for o in observations])

    async def infer(self, observation: Observation, noise_seed: int | None) -> tuple[dict, dict]:
        """(reply map, timing) of one request, once its batch has run."""
        pending = _Pending(observation, noise_seed, asyncio.get_running_loop().create_future())
        await self.queue.put(pending)
        return await pending.future

    async def run(self) -> None:
        while True:
            batch = await self._next_batch()
            await self._run_batch(batch)

    async def _next_batch(self) -> list[_Pending]:
        loop = asyncio.get_running_loop()
        batch = [await self.queue.get()]
        deadline = loop.time() + self.window_s
        while len(batch) < self.max_batch:
            if not self.queue.empty():
                batch.append(self.queue.get_nowait())
                continue
            remaining = deadline - loop.time()
            if remaining <= 0:
                break
            try:
                batch.append(await asyncio.wait_for(self.queue.get(), remaining))
            except TimeoutError:
                break
        return [p for p in batch if not p.future.done()]  # a client that went away is not computed

    async def _run_batch(self, batch: list[_Pending]) -> None:
        if not batch:
            return
        loop = asyncio.get_running_loop()
        start = time.perf_counter()
        try:
            replies = await loop.run_in_executor(
                self.executor, self.infer_batch, [p.observation for p in batch], [p.noise_seed for p in batch]
            )
        except Exception as exc:  # noqa: BLE001 -- one bad observation must not fail the others
            if len(batch) > 1:
                for p in batch:  # alone, so only the failing request gets the error
                    await self._run_batch([p])
                return
            log.exception("policy failed")
            if not batch[0].future.done():
                batch[0].future.set_exception(exc)
            return
        infer_ms = 1000.0 * (time.perf_counter() - start)
        for p, reply in zip(batch, replies, strict=True):
            if not p.future.done():
                timing = {"infer_ms": infer_ms, "batch_size": len(batch), "queue_ms": 1000.0 * (start - p.queued_at)}
                p.future.set_result((reply, timing))


class ServerBusy(G3VLAError):
    """The requests in flight already hold the memory the server may use for them."""


class PolicyServer:
    def __init__(self, policy: Any, config: ServerConfig):
        self.policy, self.config = policy, config
        self.metadata = protocol.wire_metadata(policy.metadata)
        self.cameras = list(self.metadata["cameras"])
        self.state_dim = int(self.metadata["state_dim"])
        self.batcher: Batcher | None = None
        self.inflight_bytes = 0  # of requests being decoded, queued or computed (one event loop: no lock)

    def process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self.config.api_key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {self.config.api_key}".encode()):
                return connection.respond(HTTPStatus.UNAUTHORIZED, "error: missing or wrong API key (header Authorization: Api-Key KEY)\n")
        return None

    async def handle(self, ws: ServerConnection) -> None:
        await ws.send(codec.packb(self.metadata))
        prev_total_ms = None
        try:
            async for message in ws:
                received = time.perf_counter()
                size = len(message)
                try:
                    self._admit(size)
                    self.inflight_bytes += size
                    try:
                        reply = await self._answer(message)
                    finally:
                        self.inflight_bytes -= size
                except Exception as exc:  # noqa: BLE001 -- every failure of one request is its reply
                    if not isinstance(exc, G3VLAError | codec.CodecError):
                        log.exception("request failed")
                    await ws.send(f"error: {one_line(exc)}")
                    continue
                reply["server_timing"] = {
                    **reply["server_timing"],
                    **({"prev_total_ms": prev_total_ms} if prev_total_ms is not None else {}),
                }
                await ws.send(codec.packb(reply))
                prev_total_ms = 1000.0 * (time.perf_counter() - received)
        except ConnectionClosed:
            pass

    def _admit(self, size: int) -> None:
        """Refuse a request that would take the requests in flight over max_inflight_bytes: the
        server's memory stays bounded however many clients send large requests at once."""
        limit = self.config.max_inflight_bytes
        if self.inflight_bytes and self.inflight_bytes + size > limit:
            raise ServerBusy(
                f"server busy: {self.inflight_bytes} bytes of requests in flight, and this one's {size} would pass "
                f"--max-inflight-bytes {limit}; retry"
            )

    def decode(self, message: str | bytes) -> tuple[Observation, int | None]:
        """A request frame -> the observation the policy gets (and its noise seed), or an error."""
        if isinstance(message, str):
            raise protocol.ProtocolError("requests are binary msgpack frames, got a text frame")
        return protocol.decode_request(codec.unpackb(message), self.cameras, self.state_dim)

    async def _answer(self, message: str | bytes) -> dict:
        observation, seed = self.decode(message)
        result, timing = await self.batcher.infer(observation, seed)
        protocol.check_actions(result)
        return {**result, "server_timing": timing}

    async def serve(self, on_ready: Callable[[str, int], None] | None = None, stop: asyncio.Future | None = None) -> None:
        """Serve until `stop` is done (or forever)."""
        self.batcher = Batcher(self.policy, self.config.batch_window_ms, self.config.max_batch)
        batcher_task = asyncio.create_task(self.batcher.run())
        server: Server
        async with serve(
            self.handle,
            self.config.host,
            self.config.port,
            process_request=self.process_request,
            max_size=self.config.max_message_bytes,
            compression=None,
            ping_interval=protocol.PING_INTERVAL_S,
            ping_timeout=protocol.PING_TIMEOUT_S,
        ) as server:
            host, port = server.sockets[0].getsockname()[:2]
            if on_ready is not None:
                on_ready(host, port)
            await (stop if stop is not None else asyncio.get_running_loop().create_future())
        batcher_task.cancel()
        self.batcher.executor.shutdown(wait=False, cancel_futures=True)


def run_server(policy: Any, config: ServerConfig, on_ready: Callable[[str, int], None] | None = None) -> None:
    """Serve in this thread until SIGINT or SIGTERM."""

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = loop.create_future()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, lambda: stop.done() or stop.set_result(None))
        await PolicyServer(policy, config).serve(on_ready, stop)

    asyncio.run(main())
