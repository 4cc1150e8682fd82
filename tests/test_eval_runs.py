"""`g3vla-eval` as a user runs it, against policy servers on 127.0.0.1: results survive a SIGKILL
and a rerun completes them; a server that dies mid-run stops the run with one line and leaves the
finished trials; Ray tasks on a real local Ray instance (a killed worker's trial is retried); the
scripted policy through a server process and 2 client processes succeeds as it does in process."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import psutil
import pytest

pytest.importorskip("libero")

from support.builds import frozen  # noqa: E402
from support.cli import REPO  # noqa: E402
from support.fake_policy_server import FakeServer, HeldReplies, KnownActions  # noqa: E402
from support.waits import exited, wait_until  # noqa: E402

from evaluation import protocol  # noqa: E402
from evaluation.results import read_results  # noqa: E402

EVAL = [sys.executable, "-m", "evaluation.cli"]
SMOKE = ["--suites", "libero_object", "--tasks", "0", "--videos-per-task", "0", "--quiet"]


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}


def run_eval(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([*EVAL, *map(str, args)], cwd=REPO, capture_output=True, text=True, env=_env(), timeout=timeout)


def start_eval(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [*EVAL, *map(str, args)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(), start_new_session=True
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_lines(out: Path, proc: subprocess.Popen, at_least: int) -> None:
    wait_until(lambda: len(read_results(out)) >= at_least, f"{at_least} finished trials in {out}", exited(proc))


def _wait_for_a_request(server: FakeServer, proc: subprocess.Popen) -> None:
    """Until the policy server has been asked for actions: a trial is past its env's start-up."""
    wait_until(lambda: server.requests, "a request reaching the policy server", exited(proc))


def _keys(out: Path) -> list[tuple]:
    return sorted((r["suite"], r["task_id"], r["trial"]) for r in read_results(out))


@pytest.mark.slow
def test_server_going_away_mid_run(tmp_path: Path) -> None:
    port = _free_port()
    # One request per trial (max-steps 4 <= 5 of a chunk of 8); the server dies at the second.
    server = subprocess.Popen(
        [sys.executable, "-m", "support.fake_policy_server", "--port", str(port), "--exit-after", "1"],
        cwd=REPO,
        env={**_env(), "PYTHONPATH": f"{REPO / 'tests'}{os.pathsep}{_env()['PYTHONPATH']}"},
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert "serving on" in server.stdout.readline()
        out = tmp_path / "eval"
        proc = run_eval(
            "libero",
            "--server",
            f"ws://127.0.0.1:{port}",
            "--trials-per-task",
            "3",
            "--max-steps",
            "4",
            "--out",
            out,
            "--connect-timeout",
            "1",
            *SMOKE,
        )
    finally:
        server.kill()
        server.wait()
    assert proc.returncode == 1
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    # The dropped trial was tried again, and the server, gone for good, accepted no new connection.
    assert len(errors) == 1 and "closed the connection" in errors[0] and "no policy server" in errors[0], proc.stderr[-2000:]
    assert "runs again from its start" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert _keys(out) == [("libero_object", 0, 0)]  # the finished trial is kept, the interrupted one is not recorded


def _client_processes(pid: int) -> list[psutil.Process]:
    """The spawned client processes of a g3vla-eval (not multiprocessing's resource tracker)."""
    return [p for p in psutil.Process(pid).children() if "spawn_main" in " ".join(p.cmdline())]


@pytest.mark.slow
def test_a_killed_client_and_a_sigkilled_run_lose_only_their_running_trials(tmp_path: Path) -> None:
    """A client process SIGKILLed inside a trial: its trial runs again, once. Then the whole run
    SIGKILLed with one trial finished and its results file torn mid-line: the rerun keeps the
    finished trial as it was and runs each of the others once."""
    out = tmp_path / "eval"
    max_steps = 12
    args = ["--trials-per-task", "3", "--max-steps", str(max_steps), "--out", out, *SMOKE]
    policy = HeldReplies(KnownActions(horizon=8))
    with FakeServer(policy) as server:
        proc = start_eval("libero", "--server", server.url, "--clients", "2", *args)

        def both_asking() -> list[psutil.Process] | None:
            clients = _client_processes(proc.pid)
            return clients if len(clients) >= 2 and policy.waiting >= 2 else None

        clients = wait_until(both_asking, "two clients asking for actions", exited(proc))
        # Both clients hold a trial and wait for its first reply: none can finish yet.
        assert len(clients) == 2 and policy.waiting == 2, "the two clients never both asked for actions"
        assert not read_results(out)
        clients[0].send_signal(signal.SIGKILL)
        # The killed client's reply (to no one), then the replies of one trial and one short of a
        # second, taken in whatever order the live clients ask: exactly one trial can finish.
        per_trial = math.ceil(max_steps / protocol.REPLAN_STEPS)
        policy.release(1 + per_trial + per_trial - 1)
        _wait_for_lines(out, proc, at_least=1)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        finished = read_results(out)
        assert len(finished) == 1
        with open(out / "results.jsonl", "ab") as f:  # as if killed in the middle of writing a line
            f.write(b'{"suite": "libero_obj')
        policy.release()
        rerun = run_eval("libero", "--server", server.url, *args)  # one client: how many is not what it checks
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert "1 of 3 trials already in" in rerun.stderr
    records = read_results(out)
    assert _keys(out) == [("libero_object", 0, k) for k in range(3)]  # each trial once, none lost
    assert records[:1] == finished  # the finished trial untouched
    assert all(r["steps"] == max_steps and r["success"] is False and r["error"] is None for r in records)
    assert "0/3" in rerun.stdout.replace(" ", "")  # the table of all three


def _ray_trial_processes() -> list[psutil.Process]:
    return [p for p in psutil.process_iter(["cmdline"]) if " ".join(p.info["cmdline"] or []).startswith("ray::_ray_trial")]


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # one Ray instance at a time on the machine
def test_ray_executor_retries_a_killed_worker(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    policy = HeldReplies(KnownActions(horizon=8))
    with FakeServer(policy) as server:
        proc = start_eval(
            "libero", "--server", server.url, "--executor", "ray", "--trials-per-task", "3", "--max-steps", "12", "--out", out, *SMOKE
        )
        wait_until(_ray_trial_processes, "a Ray trial worker", exited(proc))
        _wait_for_a_request(server, proc)  # a trial is stepping: its env is built
        # Listed again: Ray's worker pool may have ended a worker listed before the trial stepped.
        victims = _ray_trial_processes()
        assert victims, "no Ray trial worker left to kill"
        assert not read_results(out), "a trial finished before a worker could be killed inside one"  # none can: the replies are held
        victims[0].send_signal(signal.SIGKILL)
        policy.release()
        stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr.decode()[-2000:]
    assert _keys(out) == [("libero_object", 0, k) for k in range(3)]
    assert all(r["error"] is None and r["steps"] == 12 for r in read_results(out))


T = TypeVar("T")

# Longer than websockets' default keepalive lets a silent peer live (a ping every 20 s, closed with
# 1011 when its pong is 20 s late), which ended evaluations whose clients were starved or stopped.
FREEZE_S = 20 + 20 + 1


def _frozen_when_connected(proc: subprocess.Popen, port: int, meanwhile: Callable[[], T]) -> T:
    """Stop (SIGSTOP) the first client process seen holding a connection to the server for at least
    FREEZE_S seconds, then continue it: a trial's connection stays silent all that while. The test
    does `meanwhile` in that time (it would otherwise wait idle) and gets its result."""
    client = wait_until(lambda: _connected_client(proc.pid, port), "a client process connected to the server", exited(proc))
    with frozen([client]):
        thawed_at = time.monotonic() + FREEZE_S
        result = meanwhile()
        time.sleep(max(0.0, thawed_at - time.monotonic()))
    return result


def _connected_client(pid: int, port: int) -> psutil.Process | None:
    for client in _client_processes(pid):
        with contextlib.suppress(psutil.NoSuchProcess):
            if any(c.raddr and c.raddr.port == port and c.status == psutil.CONN_ESTABLISHED for c in client.net_connections("tcp")):
                return client
    return None


@pytest.mark.slow
def test_scripted_policy_through_server_and_two_clients(tmp_path: Path) -> None:
    """The validation in small: two scripted trials served by `g3vla-serve --policy scripted` to
    two client processes succeed, in the same number of steps as the in-process reference, though
    one client is stopped mid-trial for longer than a default websocket keepalive would allow (the
    reference trial runs in that time)."""
    from evaluation.protocol import TrialSpec
    from evaluation.scripted_reference import reference_trial
    from evaluation.trial import EnvPool, EvalRunConfig

    def reference() -> dict:
        envs = EnvPool()
        try:
            return reference_trial(TrialSpec("libero_object", 0, 0), EvalRunConfig(server="", out=str(tmp_path)), envs)
        finally:
            envs.close()

    server = subprocess.Popen(
        [sys.executable, "-m", "serving.cli", "--policy", "scripted", "--port", "0"],
        cwd=REPO,
        env=_env(),
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ready = server.stderr.readline()  # "serving scripted on ws://127.0.0.1:PORT (GET /healthz)"
        assert "serving scripted on ws://127.0.0.1:" in ready, ready
        url = ready.split(" on ")[1].split()[0]
        threading.Thread(target=server.stderr.read, daemon=True).start()  # drained, so the server never blocks on it
        out = tmp_path / "eval"
        proc = start_eval(
            "libero",
            "--server",
            url,
            "--clients",
            "2",
            "--trials-per-task",
            "2",
            "--out",
            out,
            "--suites",
            "libero_object",
            "--tasks",
            "0",
            "--videos-per-task",
            "0",  # a video renders every step; tests/test_eval_protocol.py checks videos
            "--quiet",
        )
        expected = _frozen_when_connected(proc, int(url.rsplit(":", 1)[1]), reference)
        _, stderr = proc.communicate(timeout=1500)
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert proc.returncode == 0, stderr.decode()[-3000:]
    assert b"runs again" not in stderr  # the stopped client's connection was never dropped
    records = {r["trial"]: r for r in read_results(out)}
    assert sorted(records) == [0, 1] and all(r["success"] for r in records.values()), records
    assert all(r["timing"]["requests"] == r["steps"] for r in records.values())  # chunks of one action
    assert expected["success"] and expected["steps"] == records[0]["steps"]
    summary = json.loads(run_eval("report", out, "--json").stdout)
    assert summary["all"]["successes"] == 2 and summary["protocol_step_limits"] is True
    assert (out / "report.png").stat().st_size > 0
