"""The Ray executor (Ray Data's streaming execution) on a real local Ray instance: the same cache as
a local build, byte for byte, even though one of its worker processes is killed mid-build (one
Ray build checks both: each costs a Ray start-up)."""

from __future__ import annotations

import signal

import psutil
import pytest
from support.builds import cache_digest, start_build, wait_for_done_shards
from support.waits import exited, wait_until

from cache_schemas.format import open_cache

STAGE_ACTORS = ("ray::MapWorker(MapBatches(StepActor)",)  # the actors of every step's pool


def _shard_actor_processes() -> list[psutil.Process]:
    """Ray Data's actors of the three stages alive now (a pool whose stage is finished is shut down)."""
    return [p for p in psutil.process_iter(["cmdline"]) if " ".join(p.info["cmdline"] or []).startswith(STAGE_ACTORS)]


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # one Ray instance at a time on the machine
def test_killed_worker_is_replaced_and_its_shard_retried(long_dataset, long_reference, tmp_path):
    root, profile = long_dataset
    out = tmp_path / "cache"
    build = start_build(root, profile, out, "--executor", "ray", "--workers", "1")
    wait_for_done_shards(out, build, at_least=1)
    assert build.poll() is None, "build ended before a worker could be killed"
    victims = wait_until(_shard_actor_processes, "a Ray shard worker process", exited(build))
    victims[0].send_signal(signal.SIGKILL)
    _, stderr = build.communicate(timeout=600)
    assert build.returncode == 0, stderr.decode()[-2000:]
    assert open_cache(out).is_complete()
    assert cache_digest(out) == long_reference[1]
