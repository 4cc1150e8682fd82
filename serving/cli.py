"""`g3vla-serve`: choose a policy and serve it over openpi's websocket protocol (serving/server.py).

    g3vla-serve --policy RUN_DIR [--host 127.0.0.1] [--port 8000] [--device cpu|cuda] [--api-key KEY]
                [--batch-window-ms 5] [--max-batch 16] [--max-message-bytes 33554432]
                [--max-inflight-bytes 268435456]

`--policy` is a registered name (POLICY_LOADERS below) or else a `g3vla-train --out` folder (or its
policy.safetensors). This file is the one place in `serving` that may import the trainer or the
simulator package (tests/test_layout.py). Once listening it prints one line to stderr:
`serving <what> on ws://HOST:PORT (GET /healthz)`; `--port 0` takes any free port and that line
names it. Every user error is one `error: ...` line and exit status 1.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from cache_schemas.errors import FiniteFloatRange, OneLineCommand, exit_on_user_error
from serving.server import DEFAULT_MAX_INFLIGHT_BYTES, DEFAULT_MAX_MESSAGE_BYTES, ServerConfig, run_server


def _trained_policy(path: str, device: str) -> Any:
    from trainer.inference import load_policy

    return load_policy(Path(path), device)


# name -> loader(device); anything else given to --policy is a run folder. Register a policy with
# one line here, e.g.  POLICY_LOADERS["scripted"] = _scripted_policy
POLICY_LOADERS: dict[str, Callable[[str], Any]] = {}


def _scripted_policy(device: str) -> Any:
    """LIBERO's scripted pick-and-place on privileged ground truth: the evaluation's known-success check."""
    from libero_sim.served_scripted_policy import ServedScriptedPolicy

    return ServedScriptedPolicy()


POLICY_LOADERS["scripted"] = _scripted_policy


def load(policy: str, device: str) -> Any:
    if policy in POLICY_LOADERS:
        return POLICY_LOADERS[policy](device)
    return _trained_policy(policy, device)


@click.command(cls=OneLineCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--policy", required=True, help="A g3vla-train --out folder (or its policy.safetensors), or a registered policy name.")
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to bind (0.0.0.0 exposes the server to the network).")
@click.option("--port", type=click.IntRange(0, 65535), default=8000, show_default=True, help="Port; 0 picks a free one.")
@click.option("--device", default="cpu", show_default=True, help="cpu, cuda, cuda:N, auto.")
@click.option("--api-key", default=None, help="Refuse connections without the header 'Authorization: Api-Key KEY'.")
@click.option(
    "--batch-window-ms", type=FiniteFloatRange(min=0), default=5.0, show_default=True, help="How long a batch waits for more requests."
)
@click.option("--max-batch", type=click.IntRange(min=1), default=16, show_default=True, help="Largest batch; 1 turns batching off.")
@click.option(
    "--max-message-bytes",
    type=click.IntRange(min=1024),
    default=DEFAULT_MAX_MESSAGE_BYTES,
    show_default=True,
    help="Larger requests are refused (connection closed, code 1009).",
)
@click.option(
    "--max-inflight-bytes",
    type=click.IntRange(min=1024),
    default=DEFAULT_MAX_INFLIGHT_BYTES,
    show_default=True,
    help="Requests received and not yet answered may hold this much in all; more are answered 'server busy'.",
)
@exit_on_user_error
def main(
    policy: str,
    host: str,
    port: int,
    device: str,
    api_key: str | None,
    batch_window_ms: float,
    max_batch: int,
    max_message_bytes: int,
    max_inflight_bytes: int,
) -> None:
    """Serve a policy over openpi's websocket protocol until interrupted."""
    config = ServerConfig(
        host=host,
        port=port,
        api_key=api_key,
        batch_window_ms=batch_window_ms,
        max_batch=max_batch,
        max_message_bytes=max_message_bytes,
        max_inflight_bytes=max_inflight_bytes,
    )
    loaded = load(policy, device)

    def ready(bound_host: str, bound_port: int) -> None:
        click.echo(f"serving {policy} on ws://{bound_host}:{bound_port} (GET /healthz)", err=True)

    try:
        run_server(loaded, config, on_ready=ready)
    except OSError as exc:  # the port is taken, the address is not ours
        click.echo(f"error: cannot serve on {host}:{port}: {exc.strerror or exc}", err=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
