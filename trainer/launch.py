"""`g3vla-train --nproc N`: start N ranks on this machine, as `torchrun --standalone` would.

The ranks come from torch's own elastic agent (torch.distributed.launcher, what torchrun runs),
with a rendezvous on 127.0.0.1. A rank that meets a user error (G3VLAError: every rank meets the
same one, since they open the same data) returns its message instead of a traceback, and the
launcher raises it once, so `--nproc` fails with the one line a single process would print.
"""

from __future__ import annotations

import socket
import uuid

from cache_schemas.errors import G3VLAError
from trainer.train import RunResult, TrainRunConfig, train


def run_local_ranks(run: TrainRunConfig, nproc: int) -> RunResult:
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    config = LaunchConfig(
        min_nodes=1,
        max_nodes=1,
        nproc_per_node=nproc,
        run_id=uuid.uuid4().hex,
        rdzv_backend="c10d",
        rdzv_endpoint=f"127.0.0.1:{free_port()}",
        max_restarts=0,
        monitor_interval=0.2,
        start_method="spawn",
    )
    results = elastic_launch(config, rank_main)(run)
    errors = {r for r in results.values() if isinstance(r, str)}
    if errors:
        raise G3VLAError(min(errors))
    return results[0]


def rank_main(run: TrainRunConfig) -> RunResult | str:
    """One rank: its result, or its user error's message."""
    try:
        return train(run)
    except G3VLAError as exc:
        return str(exc)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
