"""What a policy needs to know about the data it acts on: its own module, so the policies never
depend on the data loader (the loader and the inference path both produce a `DataSpec`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DataSpec:
    """What a policy needs to know about the data it trains on."""

    cameras: tuple[str, ...]
    state_dim: int
    action_dim: int
    chunk_size: int
    image_size: int
    fps: int

    @property
    def num_views(self) -> int:
        return len(self.cameras)
