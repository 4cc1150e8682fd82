"""What every step's action is handed: the plan, the experiment folder and how to run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from experiment.plan import Plan
from experiment.steps import ExperimentStep


@dataclass(frozen=True)
class Context:
    out: Path
    plan: Plan
    progress: bool = True
    executor: str = "local"  # local | ray
    address: str | None = None  # Ray cluster address (None: a local instance)
    num_gpus: float = 0.0  # per training run, under Ray

    def folder(self, key: str) -> Path:
        return self.plan.folder(self.out, key)

    def dep_folder(self, step: ExperimentStep, index: int = 0) -> Path:
        return self.folder(step.deps[index])

    def ray(self) -> Any:
        """The Ray module of the session experiment/cli.py opened (executor ray only)."""
        import ray

        return ray
