"""What every step's action is handed: the plan, the experiment folder and how to run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from experiment.plan import Plan


@dataclass(frozen=True)
class Context:
    out: Path
    plan: Plan
    progress: bool = True
    executor: str = "local"  # local | ray
    address: str | None = None  # Ray cluster address (None: a local instance)
    num_gpus: float = 0.0  # per training run, under Ray
    records: Path | None = None  # where each finished evaluation is published (None: not published)

    def folder(self, key: str) -> Path:
        return self.plan.folder(self.out, key)

    def ray(self) -> Any:
        """The Ray module of the session experiment/cli.py opened (executor ray only)."""
        import ray

        return ray
