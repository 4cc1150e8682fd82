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
from ..learned import INVALID_CONF_LOGIT, check_batch_size, compute_dtype, learned_info
from .checkpoint import load_checkpoint
from .config import Pi3XConfig
from .model import Pi3XNet

# Bump when a change here would change the numbers a cache holds for the same checkpoint.
IMPLEMENTATION_VERSION = "1"
UPSTREAM = "yyfz/Pi3@9fa3ddb"
WEIGHTS_LICENCE = "CC-BY-NC-4.0"  # yyfz233/Pi3X's model card; the code is BSD-3-Clause


class Pi3XTeacher:
    def __init__(
        self,
        net: Pi3XNet,
        *,
        checkpoint_sha256: str | None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        batch_size: int = 32,
        repo_id: str | None = None,
    ) -> None:
        """`dtype` is the autocast dtype of the transformers; None means bf16 on CUDA, fp32
        elsewhere. Weights stay fp32 and the conv heads always run in fp32."""
        self.device = torch.device(device)
        self.dtype = compute_dtype(self.device, dtype)
        self.batch_size = check_batch_size(batch_size)
        self.net = net.to(self.device).eval().requires_grad_(False)
        self.info = self.describe(net.config, checkpoint_sha256, self.device, self.dtype, repo_id)

    @staticmethod
    def describe(
        config: Pi3XConfig,
        checkpoint_sha256: str | None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        repo_id: str | None = None,
    ) -> TeacherInfo:
        """The info of a teacher built with these arguments, without building it (a Ray driver
        describes the teacher that its GPU workers load)."""
        return learned_info(
            "pi3x",
            f"g3vla-pi3x {IMPLEMENTATION_VERSION} ({UPSTREAM})",
            checkpoint_sha256,
            config.as_dict(),
            compute_dtype(device, dtype),
            WEIGHTS_LICENCE,
            repo_id,
        )

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        config: Pi3XConfig | None = None,
        batch_size: int = 32,
        repo_id: str | None = None,
    ) -> Pi3XTeacher:
        """The released weights; raises CheckpointError when the file does not fit."""
        with torch.device("meta"):  # the checkpoint supplies every tensor; allocate nothing twice
            net = Pi3XNet(config or Pi3XConfig.full())
        report = load_checkpoint(net, path)
        return cls(net, checkpoint_sha256=report.sha256, device=device, dtype=dtype, batch_size=batch_size, repo_id=repo_id)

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
