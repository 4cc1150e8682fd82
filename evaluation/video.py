"""MP4 videos of trials with PyAV (the encoder library LeRobot uses): both cameras side by side,
at the control rate, one file per trial named by suite, task, trial, placements (when not the init
states), camera shift (when the camera moved), withheld cameras (`_no-wrist`; the video shows what was rendered) and outcome, so none
overwrites another. Written under a `.partial` name and renamed when the trial ends."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evaluation.protocol import TrialSpec
from evaluation.withhold import label
from libero_sim import simulator
from libero_sim.placements import BENCHMARK


def video_path(out: Path, spec: TrialSpec, outcome: str) -> Path:
    placed = "" if spec.placements == BENCHMARK else f"_{spec.placements}"
    shift = "" if spec.camera_shift == "none" else f"_{spec.camera_shift}"
    withheld = f"_no-{label(spec.withhold)}" if spec.withhold else ""
    return Path(out) / "videos" / spec.suite / f"task{spec.task_id:02d}_trial{spec.trial:03d}{placed}{shift}{withheld}_{outcome}.mp4"


class TrialVideo:
    """Frames appended one control step at a time; `finish(outcome)` names the file."""

    def __init__(self, out: Path, spec: TrialSpec) -> None:
        import av

        self._final = lambda outcome: video_path(out, spec, outcome)
        self._path = self._final("partial")
        self._path.parent.mkdir(parents=True, exist_ok=True)
        self._container = av.open(str(self._path), mode="w")
        self._stream = None
        self._av = av

    def add(self, frames: dict[str, simulator.CameraFrame]) -> None:
        image = np.concatenate([frames[c].rgb for c in simulator.CAMERAS], axis=1)
        if self._stream is None:
            self._stream = self._container.add_stream("libx264", rate=simulator.CONTROL_FREQ_HZ)
            self._stream.height, self._stream.width = image.shape[:2]
            self._stream.pix_fmt = "yuv420p"
            self._stream.options = {"crf": "23", "preset": "veryfast"}
        for packet in self._stream.encode(self._av.VideoFrame.from_ndarray(image, format="rgb24")):
            self._container.mux(packet)

    def finish(self, outcome: str) -> Path:
        if self._stream is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
        self._container.close()
        final = self._final(outcome)
        self._path.replace(final)
        return final

    def abandon(self) -> None:
        self._container.close()
        self._path.unlink(missing_ok=True)
