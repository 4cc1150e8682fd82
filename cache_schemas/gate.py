"""The supervision gate (paper eq. 5): a pixel is supervised when sigmoid(conf_logit) > tau."""

from __future__ import annotations

import math

import numpy as np


def gate_threshold(tau: float) -> float:
    """The logit above which sigmoid(logit) > tau; comparing logits avoids exp overflow."""
    if not 0.0 < tau < 1.0:
        raise ValueError(f"gate tau must be in (0, 1), got {tau}")
    return math.log(tau / (1.0 - tau))


def gate_mask(conf_logit: np.ndarray, tau: float) -> np.ndarray:
    return np.asarray(conf_logit, dtype=np.float32) > gate_threshold(tau)
