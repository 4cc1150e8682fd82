"""Ground-truth targets from simulator depth (docs/design.md, Teachers: `sim_depth`)."""

from __future__ import annotations

import numpy as np

from cache_schemas.camera import ray_map
from cache_schemas.format import CHANNELS, CONF_LOGIT, LOG_Z, METRIC_DEPTH, RAY
from teacher.base import TeacherBatch, TeacherInfo, per_view_targets

# Far from the gate (sigmoid(20) ~ 1, sigmoid(-20) ~ 2e-9) for any tau in (0, 1); exact in float16.
VALID_LOGIT = 20.0
INVALID_LOGIT = -20.0


class SimDepthTeacher:
    """Ray from K (rule 4), log z from planar depth; depth that is non-finite or <= 0 is gated off.

    The depth it receives is already nearest-neighbour resized by the convert step.
    """

    def __init__(self) -> None:
        self.info = TeacherInfo(
            name="sim_depth",
            version="1",
            checkpoint_sha256=None,
            config={"valid_logit": VALID_LOGIT, "invalid_logit": INVALID_LOGIT},
            depth_kind=METRIC_DEPTH,
        )

    def predict(self, batch: TeacherBatch) -> np.ndarray:
        if batch.depth is None:
            raise ValueError("sim_depth needs depth")
        return per_view_targets(batch, self._predict_views)

    def _predict_views(self, batch: TeacherBatch) -> np.ndarray:
        depth, K, valid = batch.depth[:, 0], batch.K[:, 0], batch.valid[:, 0]
        b, h, w = depth.shape
        out = np.empty((b, len(CHANNELS), h, w), dtype=np.float32)
        rays: dict[bytes, np.ndarray] = {}  # intrinsics rarely change between frames
        for i in range(b):
            key = K[i].tobytes()
            if key not in rays:
                rays[key] = ray_map(K[i], h, w)
            out[i, RAY] = rays[key]
        ok = np.isfinite(depth)
        np.greater(depth, 0, out=ok, where=ok)
        log_z = out[:, LOG_Z]
        log_z[...] = 0.0
        np.log(depth, out=log_z, where=ok)
        ok &= valid[:, None, None]
        out[:, CONF_LOGIT] = np.where(ok, np.float32(VALID_LOGIT), np.float32(INVALID_LOGIT))
        return out
