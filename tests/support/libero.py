"""The test run's one LIBERO recording: two scripted episodes (libero_object, then libero_spatial)
from packaged init states (the evaluation tests compare trials with its frames), LIBERO_STEPS frames
each at the recorder's 256 px, recorded once per run in the real simulator (conftest's
`libero_recording`)."""

from __future__ import annotations

from pathlib import Path

import pytest

LIBERO_SUITES = ("libero_object", "libero_spatial")
LIBERO_STEPS = 50  # enough for the arm to move and the gripper to start closing
LIBERO_SIZE = 256


def record_with_frames(root: Path, **kwargs) -> tuple[Path, list[dict]]:
    """`record_libero(root, **kwargs)` and the exact frames it handed to LeRobot (spied on the way in)."""
    import numpy as np

    from libero_sim import recorder, scripted_rollout

    frames: list[dict] = []
    original = scripted_rollout.dataset_frame

    def spy(*args, **kw):
        frame = original(*args, **kw)
        frames.append({k: np.array(v) if isinstance(v, np.ndarray) else v for k, v in frame.items()})
        return frame

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(scripted_rollout, "dataset_frame", spy)
        out = recorder.record_libero(root, progress=False, **kwargs)
    return out, frames
