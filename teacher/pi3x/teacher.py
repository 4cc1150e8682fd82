"""The pi3X teacher: stored-convention frames -> raw pi3X targets, one frame per sequence.

Targets are the point head's raw xy and raw log z and the confidence head's raw logit
(docs/design.md, Teachers); their channel order equals the cache's (ray_x, ray_y, log_z, conf_logit).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from cache_schemas.format import CHANNELS, CONF_LOGIT

from ..base import TeacherBatch, TeacherInfo, per_view_targets
from .checkpoint import load_checkpoint
from .config import Pi3XConfig
from .model import Pi3XNet

# Bump when a change here would change the numbers a cache holds for the same checkpoint.
IMPLEMENTATION_VERSION = "1"
UPSTREAM = "yyfz/Pi3@9fa3ddb"

# Invalid views are not run; their slots get a logit far below any gate so they supervise nothing
# even for a reader that ignores `valid`.
INVALID_CONF_LOGIT = -30.0


def compute_dtype(device: torch.device, dtype: torch.dtype | None) -> torch.dtype:
    """The autocast dtype of the transformers: bf16 on CUDA, fp32 elsewhere, unless asked."""
    return dtype or (torch.bfloat16 if device.type == "cuda" else torch.float32)


class Pi3XTeacher:
    def __init__(
        self,
        net: Pi3XNet,
        *,
        checkpoint_sha256: str | None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        batch_size: int = 32,
    ) -> None:
        """`dtype` is the autocast dtype of the transformers; None means bf16 on CUDA, fp32
        elsewhere. Weights stay fp32 and the conv heads always run in fp32."""
        self.device = torch.device(device)
        self.dtype = compute_dtype(self.device, dtype)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = batch_size
        self.net = net.to(self.device).eval().requires_grad_(False)
        self.info = self.describe(net.config, checkpoint_sha256, self.device, self.dtype)

    @staticmethod
    def describe(config: Pi3XConfig, checkpoint_sha256: str | None, device: str | torch.device = "cpu", dtype: torch.dtype | None = None) -> TeacherInfo:
        """The info of a teacher built with these arguments, without building it (a Ray driver
        describes the teacher that its GPU workers load)."""
        dtype = compute_dtype(torch.device(device), dtype)
        return TeacherInfo(
            name="pi3x",
            version=f"g3vla-pi3x {IMPLEMENTATION_VERSION} ({UPSTREAM})",
            checkpoint_sha256=checkpoint_sha256,
            config={**config.as_dict(), "compute_dtype": str(dtype).removeprefix("torch.")},
            random_init=checkpoint_sha256 is None,
        )

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        config: Pi3XConfig | None = None,
        batch_size: int = 32,
    ) -> Pi3XTeacher:
        """The released weights; raises CheckpointError when the file does not fit."""
        with torch.device("meta"):  # the checkpoint supplies every tensor; allocate nothing twice
            net = Pi3XNet(config or Pi3XConfig.full())
        report = load_checkpoint(net, path)
        return cls(net, checkpoint_sha256=report.sha256, device=device, dtype=dtype, batch_size=batch_size)

    @classmethod
    def random_init(
        cls,
        config: Pi3XConfig,
        device: str | torch.device = "cpu",
        seed: int = 0,
        dtype: torch.dtype | None = None,
        batch_size: int = 32,
    ) -> Pi3XTeacher:
        """Seeded random weights, for tests and benchmarks; info.random_init says so."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = Pi3XNet(config)  # built on the CPU so the weights do not depend on the device
        return cls(net, checkpoint_sha256=None, device=device, dtype=dtype, batch_size=batch_size)

    def predict_raw(self, images: Tensor) -> Tensor:
        """images (B, 3, H, W) float in [0, 1] -> raw outputs (B, 4, H, W) float32 on the device."""
        images = images.to(self.device, torch.float32)
        use_autocast = self.dtype != torch.float32
        with torch.inference_mode(), torch.autocast(self.device.type, self.dtype, enabled=use_autocast):
            return self.net(images).float()

    def predict(self, batch: TeacherBatch) -> np.ndarray:
        """Every view on its own (N = 1 view per sequence), many views per forward pass."""
        if batch.rgb.dtype != np.uint8 or batch.rgb.ndim != 5 or batch.rgb.shape[-1] != 3:
            raise ValueError(f"expected (B, V, H, W, 3) uint8 frames, got {batch.rgb.dtype} {batch.rgb.shape}")
        return per_view_targets(batch, self._predict_views)

    def _predict_views(self, batch: TeacherBatch) -> np.ndarray:
        rgb = batch.rgb[:, 0]
        count, height, width, _ = rgb.shape
        out = np.zeros((count, len(CHANNELS), height, width), dtype=np.float32)
        out[:, CONF_LOGIT] = INVALID_CONF_LOGIT
        todo = np.flatnonzero(np.asarray(batch.valid[:, 0], dtype=bool))
        for start in range(0, len(todo), self.batch_size):
            rows = todo[start : start + self.batch_size]
            frames = torch.from_numpy(rgb[rows]).to(self.device)  # fancy indexing copies: contiguous
            images = frames.permute(0, 3, 1, 2).float() / 255.0
            out[rows] = self.predict_raw(images).cpu().numpy()
        return out
