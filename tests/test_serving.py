"""The policy server as a user meets it: a real `g3vla-serve` process on 127.0.0.1 serving a trained
policy, real websocket clients (ours, raw `websockets`, and openpi's own client in its own venv),
the metadata frame, /healthz, the bad-input sweep, the API key, and concurrent clients whose
replies must each be the answer to their own request."""

from __future__ import annotations

import contextlib
import json
import subprocess
import threading
import urllib.request

import numpy as np
import pytest
from support.serving import OPENPI_PYTHON, ServerProcess, train_tiny
from support.trainer import synthetic_cache
from support.waits import wait_until
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from cache_schemas.observation import Observation
from serving import codec, protocol
from serving.client import PolicyClient
from trainer.inference import load_policy

API_KEY = "test-key-123"
MAX_MESSAGE_BYTES = 1_000_000
HEADERS = {"Authorization": f"Api-Key {API_KEY}"}
# One worker runs the module, so its trained policy and server (module fixtures) are made once, not once a worker.
pytestmark = pytest.mark.xdist_group("test_serving")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, synthetic_dataset):
    return train_tiny(synthetic_cache(tmp_path_factory, synthetic_dataset), tmp_path_factory.mktemp("serve_run") / "run")


@pytest.fixture(scope="module")
def policy(run_dir):
    """The same policy in this process: what the server's answers must equal."""
    return load_policy(run_dir, "cpu")


@pytest.fixture(scope="module")
def server(run_dir):
    extra = ["--api-key", API_KEY, "--batch-window-ms", "20", "--max-message-bytes", str(MAX_MESSAGE_BYTES)]
    with ServerProcess(run_dir, *extra) as proc:
        yield proc


def make_observation(cameras: list[str], i: int, size: tuple[int, int] = (96, 128)) -> Observation:
    """A distinct observation per i: its own images, camera poses, state and prompt."""
    rng = np.random.default_rng(i)
    h, w = size
    K = np.array([[0.9 * w, 0.0, w / 2], [0.0, 0.9 * w, h / 2], [0.0, 0.0, 1.0]])
    angle = 0.1 * i
    R = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R, [0.1 * i, 0.2, 1.0]
    return Observation(
        images={c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in cameras},
        intrinsics={c: K.astype(np.float32) for c in cameras},
        extrinsics={c: c2w.astype(np.float32) for c in cameras},
        state=rng.normal(size=8).astype(np.float32),
        prompt=f"task number {i}",
    )


@pytest.mark.slow
def test_round_trip_metadata_and_healthz(server, policy):
    with urllib.request.urlopen(f"http://{server.address}/healthz", timeout=30) as reply:
        assert reply.status == 200
    with PolicyClient(server.url, api_key=API_KEY) as client:
        meta = client.metadata
        assert meta["cameras"] == ["front", "side"] and (meta["state_dim"], meta["action_dim"], meta["action_horizon"]) == (8, 7, 4)
        assert set(meta["observation_keys"]) >= {
            "observation/images/front",
            "observation/intrinsics/side",
            "observation/extrinsics/front",
            "observation/state",
            "prompt",
        }
        obs = make_observation(meta["cameras"], 0)
        reply = client.infer(protocol.encode_observation(obs, noise_seed=11))
    assert reply["actions"].shape == (4, 7) and reply["actions"].dtype == np.float32
    np.testing.assert_allclose(reply["actions"], policy.infer(obs, noise_seed=11)["actions"], atol=1e-5, rtol=0)
    assert reply["server_timing"]["batch_size"] == 1 and reply["server_timing"]["infer_ms"] > 0


OPENPI_SCRIPT = r"""
import json, sys
import numpy as np
from openpi_client import websocket_client_policy
host, port, key, path = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
obs = dict(np.load(path))
obs["prompt"] = str(obs["prompt"])
obs["noise_seed"] = int(obs["noise_seed"])
client = websocket_client_policy.WebsocketClientPolicy(host, port, api_key=key)
meta = client.get_server_metadata()
reply = client.infer(obs)
try:
    client.infer({"prompt": "no images"})
    error = None
except RuntimeError as exc:
    error = str(exc)
print(json.dumps({"cameras": meta["cameras"], "actions": reply["actions"].tolist(), "error": error, "numpy": np.__version__}))
"""


@pytest.mark.skipif(
    not OPENPI_PYTHON.is_file(),
    reason=f"openpi's client needs its own venv: make openpi-client (or set G3VLA_OPENPI_PYTHON); looked for {OPENPI_PYTHON}",
)
def test_openpis_own_client(server, policy, tmp_path):
    obs = make_observation(["front", "side"], 3)
    wire = protocol.encode_observation(obs, noise_seed=5)
    np.savez(tmp_path / "obs.npz", **wire)
    proc = subprocess.run(
        [str(OPENPI_PYTHON), "-c", OPENPI_SCRIPT, server.host, str(server.port), API_KEY, str(tmp_path / "obs.npz")],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    assert out["numpy"].startswith("1.")  # really the other venv
    assert out["cameras"] == ["front", "side"]
    np.testing.assert_allclose(np.array(out["actions"], np.float32), policy.infer(obs, noise_seed=5)["actions"], atol=1e-5, rtol=0)
    assert "error: the request lacks observation/images/front" in out["error"]


def _bad(**changes):
    """A valid request of observation 1, with keys replaced (None: removed)."""
    msg = protocol.encode_observation(make_observation(["front", "side"], 1), noise_seed=1)
    for key, value in changes.items():
        key = key.replace("__", "/")
        if value is None:
            msg.pop(key)
        else:
            msg[key] = value
    return codec.packb(msg)


def _nonrigid() -> np.ndarray:
    pose = np.eye(4, dtype=np.float32)
    pose[:3, :3] *= 2.0
    return pose


def _malformed_array() -> bytes:
    import msgpack

    msg = protocol.encode_observation(make_observation(["front", "side"], 1))
    packed = {k: v for k, v in msg.items() if k != "observation/state"}
    raw = codec.packb(packed)
    state = {b"__ndarray__": True, b"data": b"\x00" * 5, b"dtype": "<f4", b"shape": [8]}
    return msgpack.packb({**msgpack.unpackb(raw, raw=False), "observation/state": state}, use_bin_type=True)


BAD_REQUESTS = {
    "garbage bytes": (b"\xc1\xc1\xc1 not msgpack", "not a msgpack message"),
    "not a map": (codec.packb([1, 2, 3]), "must be a msgpack map"),
    "text frame": ("hello", "binary msgpack frames"),
    "missing camera": (_bad(observation__images__side=None), "lacks observation/images/side"),
    "float image": (_bad(observation__images__front=np.zeros((96, 128, 3), np.float32)), "must be uint8"),
    "gray image": (_bad(observation__images__front=np.zeros((96, 128), np.uint8)), "(H, W, 3)"),
    "K of wrong shape": (_bad(observation__intrinsics__front=np.eye(3, 4, dtype=np.float32)), "shape (3, 3)"),
    "integer K": (_bad(observation__intrinsics__front=np.eye(3, dtype=np.int64)), "float array"),
    "non-rigid pose": (_bad(observation__extrinsics__side=_nonrigid()), "not orthonormal"),
    "NaN state": (_bad(observation__state=np.full(8, np.nan, np.float32)), "not finite in float32"),
    "state that overflows float32": (
        _bad(observation__state=np.full(8, 1e300)),
        "observation/state holds values that are not finite in float32",
    ),
    "focal length 1e-30": (_bad(observation__intrinsics__front=np.diag([1e-30, 1e-30, 1.0])), "focal lengths"),
    "principal point outside the image": (
        _bad(observation__intrinsics__front=np.array([[100.0, 0, 900], [0, 100, 48], [0, 0, 1]])),
        "principal point is outside the 128x96",
    ),
    "mirrored pose": (_bad(observation__extrinsics__side=np.diag([-1.0, 1.0, 1.0, 1.0])), "det -1"),
    "short state": (_bad(observation__state=np.zeros(7, np.float32)), "shape (8,)"),
    "no prompt": (_bad(prompt=None), "prompt must be a str"),
    "bad noise seed": (_bad(noise_seed="x"), "noise_seed"),
    "array bytes do not match": (_malformed_array(), "does not match"),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(BAD_REQUESTS))
def test_bad_request_gets_one_error_line_and_the_connection_goes_on(server, case):
    payload, needle = BAD_REQUESTS[case]
    with connect(server.url, additional_headers=HEADERS, compression=None, open_timeout=30) as ws:
        codec.unpackb(ws.recv(timeout=60))  # metadata
        ws.send(payload)
        reply = ws.recv(timeout=60)
        assert isinstance(reply, str) and reply.startswith("error: ") and "\n" not in reply, reply
        assert needle in reply, reply
        ws.send(_bad())  # a valid request right after, on the same connection
        ok = ws.recv(timeout=120)
        assert isinstance(ok, bytes) and codec.unpackb(ok)["actions"].shape == (4, 7)


def test_oversized_message_closes_that_connection_only(server):
    big = codec.packb({"observation/images/front": np.zeros(MAX_MESSAGE_BYTES + 10, np.uint8)})
    with connect(server.url, additional_headers=HEADERS, compression=None, open_timeout=30) as ws:
        ws.recv(timeout=60)
        ws.send(big)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=60)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009  # message too big
    with PolicyClient(server.url, api_key=API_KEY) as client:  # the server goes on
        assert client.infer(protocol.encode_observation(make_observation(client.metadata["cameras"], 2)))["actions"].shape == (4, 7)


@pytest.mark.parametrize("headers", [None, {"Authorization": "Api-Key wrong"}, {"Authorization": API_KEY}])
def test_wrong_api_key_is_refused(server, headers):
    with pytest.raises(InvalidStatus) as refused:
        connect(server.url, additional_headers=headers, open_timeout=30)
    assert refused.value.response.status_code == 401
    with PolicyClient(server.url, api_key=API_KEY) as client:
        assert client.infer(protocol.encode_observation(make_observation(client.metadata["cameras"], 2)))["actions"].shape == (4, 7)


@pytest.mark.parametrize("clients", [1, 2, 4, 8])
def test_concurrent_clients_each_get_their_own_answer(server, policy, clients):
    per_client = 4
    ids = [(c, r) for c in range(clients) for r in range(per_client)]
    observations = {k: make_observation(["front", "side"], 100 * clients + 10 * k[0] + k[1]) for k in ids}
    seeds = {k: 1000 * clients + 10 * k[0] + k[1] for k in ids}
    expected = dict(
        zip(ids, (r["actions"] for r in policy.infer_batch([observations[k] for k in ids], [seeds[k] for k in ids])), strict=True)
    )
    replies: dict[tuple[int, int], dict] = {}
    errors: list[BaseException] = []

    def client_loop(c: int) -> None:
        try:
            with PolicyClient(server.url, api_key=API_KEY, reply_timeout_s=120) as client:
                for r in range(per_client):
                    replies[(c, r)] = client.infer(protocol.encode_observation(observations[(c, r)], noise_seed=seeds[(c, r)]))
        except BaseException as exc:  # noqa: BLE001 -- reported below
            errors.append(exc)

    threads = [threading.Thread(target=client_loop, args=(c,)) for c in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    assert not errors, errors
    assert sorted(replies) == ids  # none lost
    for k in ids:
        np.testing.assert_allclose(replies[k]["actions"], expected[k], atol=1e-4, rtol=0, err_msg=str(k))
        nearest_other = min(np.abs(replies[k]["actions"] - expected[j]).max() for j in ids if j != k) if len(ids) > 1 else np.inf
        assert nearest_other > 1e-2  # the answers are told apart by content
    if clients == 8:
        assert max(r["server_timing"]["batch_size"] for r in replies.values()) > 1  # batched forward passes happened


@contextlib.contextmanager
def in_process_server(served, config=None):
    """A PolicyServer for `served` on its own event loop thread, on 127.0.0.1; yields its URL."""
    import asyncio

    from serving.server import PolicyServer, ServerConfig

    loop = asyncio.new_event_loop()
    stop = loop.create_future()
    ready, where = threading.Event(), {}

    def on_ready(host: str, port: int) -> None:
        where["url"] = f"ws://{host}:{port}"
        ready.set()

    server = PolicyServer(served, config or ServerConfig(port=0))
    thread = threading.Thread(target=loop.run_until_complete, args=(server.serve(on_ready, stop),), daemon=True)
    thread.start()
    assert ready.wait(60)
    try:
        yield where["url"]
    finally:
        loop.call_soon_threadsafe(stop.set_result, None)
        thread.join(30)
        assert not thread.is_alive()
        loop.close()


def test_a_policy_with_only_infer_is_served(policy):
    """Any object with .metadata and .infer is served (each observation of a batch on its own)."""

    class InferOnly:
        metadata = policy.metadata

        def infer(self, observation):
            return policy.infer(observation, noise_seed=0)

    obs = make_observation(policy.metadata["cameras"], 4)
    with in_process_server(InferOnly()) as url, PolicyClient(url) as client:
        reply = client.infer(protocol.encode_observation(obs))
    np.testing.assert_allclose(reply["actions"], policy.infer(obs, noise_seed=0)["actions"], atol=1e-5, rtol=0)


def test_non_finite_actions_are_never_sent(policy):
    """The trained policy, made to answer NaN for one prompt: that request gets an error frame
    naming the cause, and the next request on the same connection gets its finite actions."""

    class NaNForOnePrompt:
        metadata = policy.metadata

        def infer(self, observation):
            reply = policy.infer(observation, noise_seed=0)
            if observation.prompt == "task number 7":
                reply["actions"] = np.where(np.arange(reply["actions"].size).reshape(reply["actions"].shape) == 3, np.nan, reply["actions"])
            return reply

    with in_process_server(NaNForOnePrompt()) as url, connect(url, compression=None, open_timeout=30) as ws:
        codec.unpackb(ws.recv(timeout=60))
        ws.send(codec.packb(protocol.encode_observation(make_observation(policy.metadata["cameras"], 7))))
        reply = ws.recv(timeout=120)
        assert isinstance(reply, str) and reply.startswith("error: ") and "non-finite actions (1 of 28 values" in reply, reply
        ws.send(codec.packb(protocol.encode_observation(make_observation(policy.metadata["cameras"], 8))))
        assert np.isfinite(codec.unpackb(ws.recv(timeout=120))["actions"]).all()


def test_requests_beyond_the_inflight_bound_are_told_the_server_is_busy(policy):
    """Three clients at once against a bound that holds one request: while the first one's inference
    is held (until both others have their replies, not for a time), the other two get `error: server
    busy` at once; then the first is answered and the server goes on."""
    from serving.server import ServerConfig

    release = threading.Event()

    class Held:
        metadata = policy.metadata

        def infer(self, observation):
            release.wait(300)  # set once the others are answered; the bound only ends a hang
            return policy.infer(observation, noise_seed=0)

    payload = codec.packb(protocol.encode_observation(make_observation(policy.metadata["cameras"], 3)))
    replies: list = []

    def send_one(url: str) -> None:
        with connect(url, compression=None, open_timeout=30) as ws:
            ws.recv(timeout=60)
            ws.send(payload)
            replies.append(ws.recv(timeout=300))

    with in_process_server(Held(), ServerConfig(port=0, max_inflight_bytes=int(1.5 * len(payload)), batch_window_ms=0)) as url:
        threads = [threading.Thread(target=send_one, args=(url,)) for _ in range(3)]
        for t in threads:
            t.start()
        wait_until(lambda: len(replies) >= 2, "two of the three clients answered")
        release.set()
        for t in threads:
            t.join(300)
        busy = [r for r in replies if isinstance(r, str)]
        assert len(replies) == 3 and len(busy) == 2 and isinstance(replies[-1], bytes), replies
        assert all(r.startswith("error: server busy") and "--max-inflight-bytes" in r for r in busy), busy
        send_one(url)  # the bound is free again
        assert isinstance(replies[-1], bytes)


def test_a_server_that_drops_the_connection_before_its_metadata_is_a_lost_connection():
    """A server dying as it accepts (the handshake done, no metadata frame yet) is a dropped
    connection the caller may retry, not an error of whatever the caller was running."""
    from websockets.sync.server import serve

    from serving.client import PolicyConnectionLost

    with serve(lambda ws: ws.close(1011, "going away"), "127.0.0.1", 0) as dropping:
        thread = threading.Thread(target=dropping.serve_forever, daemon=True)
        thread.start()
        port = dropping.socket.getsockname()[1]
        with pytest.raises(PolicyConnectionLost, match="closed the connection"):
            PolicyClient(f"ws://127.0.0.1:{port}", connect_timeout_s=5)
        dropping.shutdown()
    thread.join(10)
