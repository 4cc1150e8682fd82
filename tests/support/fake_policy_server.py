"""A test-only policy server on 127.0.0.1 speaking openpi's websocket protocol (metadata frame on
connect, one msgpack reply per request, a text frame and close 1011 on error), serving a policy
object (`.metadata`, `.infer`). It records every request and reply, and can go away after a number
of requests, as a crashed server would. Runs in a thread (`FakeServer`) or as its own process
(`python -m support.fake_policy_server --policy known|scripted --port P [--exit-after N]`)."""

from __future__ import annotations

import argparse
import os
import threading
import time
import traceback
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import ServerConnection, serve

from serving import codec

ACTION_DIM = 7


class KnownActions:
    """Distinct, small, seeded actions in chunks of `horizon`, gripper open; remembers each chunk."""

    def __init__(self, horizon: int = 8, cameras: tuple[str, ...] = ("agentview", "wrist"), seed: int = 0) -> None:
        self.metadata = {"policy": "known", "cameras": list(cameras), "state_dim": 8, "action_dim": ACTION_DIM, "action_horizon": horizon}
        self._rng = np.random.default_rng(seed)
        self.chunks: list[np.ndarray] = []

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        chunk = self._rng.uniform(-0.2, 0.2, (self.metadata["action_horizon"], ACTION_DIM)).astype(np.float32)
        chunk[:, 6] = -1.0
        self.chunks.append(chunk)
        return {"actions": chunk}


class HeldReplies:
    """`policy`'s replies held back until a test releases them, all at once or a number at a time:
    while they are held, no trial can finish, so a test acts inside running trials without racing
    them. `waiting` is how many requests wait for a reply."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.metadata = policy, policy.metadata
        self.waiting = 0
        self._left: int | None = 0  # replies still to give; None: every one
        self._changed = threading.Condition()

    def release(self, replies: int | None = None) -> None:
        """Let `replies` more replies go (every one from now on when None)."""
        with self._changed:
            self._left = None if replies is None or self._left is None else self._left + replies
            self._changed.notify_all()

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        with self._changed:
            self.waiting += 1
            given = self._changed.wait_for(lambda: self._left is None or self._left > 0, timeout=600)  # 600 s: only a hang
            self.waiting -= 1
            if not given:
                raise TimeoutError("the held replies were never released")
            if self._left is not None:
                self._left -= 1
        return self.policy.infer(observation)


class FakeServer:
    """`with FakeServer(policy) as server:` serves on `server.url` from a thread; `server.requests`
    holds every decoded observation in arrival order."""

    def __init__(self, policy: Any, port: int = 0, exit_after: int | None = None) -> None:
        self.policy = policy
        self.exit_after = exit_after
        self.requests: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._server = serve(self._handle, "127.0.0.1", port, compression=None, max_size=16 << 20)
        self.port = self._server.socket.getsockname()[1]
        self.url = f"ws://127.0.0.1:{self.port}"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    def _handle(self, ws: ServerConnection) -> None:
        try:
            self._serve(ws)
        except ConnectionClosed:  # a client that was killed
            pass

    def _serve(self, ws: ServerConnection) -> None:
        ws.send(codec.packb(self.policy.metadata))
        for message in ws:
            try:
                observation = codec.unpackb(message)
                with self._lock:
                    self.requests.append(observation)
                    count = len(self.requests)
                if self.exit_after is not None and count > self.exit_after:
                    self.on_exit()
                    return
                t0 = time.perf_counter()
                reply = self.policy.infer(observation)
                reply["server_timing"] = {"infer_ms": 1000 * (time.perf_counter() - t0)}
                ws.send(codec.packb(reply))
            except Exception:  # noqa: BLE001 -- openpi: the traceback as text, then close 1011
                ws.send(traceback.format_exc())
                ws.close(1011, "internal error")
                return

    def on_exit(self) -> None:
        """Going away: in a thread, stop serving (connections drop); a process overrides this."""
        threading.Thread(target=self._server.shutdown, daemon=True).start()
        raise ConnectionAbortedError("fake server going away")

    def __enter__(self) -> FakeServer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.shutdown()
        self._thread.join(timeout=10)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--policy", choices=["known", "scripted"], default="known")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument("--exit-after", type=int, default=None, help="Die (os._exit) at this many requests plus one.")
    args = parser.parse_args()
    if args.policy == "scripted":
        from libero_sim.served_scripted_policy import ServedScriptedPolicy

        policy: Any = ServedScriptedPolicy()
    else:
        policy = KnownActions(args.horizon)
    server = FakeServer(policy, args.port, args.exit_after)
    server.on_exit = lambda: os._exit(3)  # a crashed server: every connection drops at once
    print(f"serving on {server.url}", flush=True)
    server._server.serve_forever()


if __name__ == "__main__":
    main()
