"""The one path between the data a policy sees and the tensors its model takes, for training and
for inference alike (openpi's transforms.py: input and output groups, as data).

`PolicyTransforms` holds everything the path needs, as plain data: the cameras in the trained view
order with each one's transform from the upright pinhole view to the cache's stored image (the
cache attribute `conventions.cameras.<name>.cache_from_pinhole`), the image size, the state and
action normalisation (LeRobot's MEAN_STD with the dataset's statistics) and the tokenizer. The
training data builds it from the cache and its dataset (trainer/data.py); a loaded policy builds
it from `policy.safetensors` (trainer/policy_file.py), so both sides run these same functions.

Input group, one step each:
- views: the upright pinhole image of each camera, with its K and camera-to-world, becomes the
  cache's stored image by `cache_schemas.frames.convert_view` (the pipeline's own conversion: flip
  per the cache conventions, resize to the image size, K and pose updated per docs/design.md rule 3),
  stacked in the trained view order (slot v is camera v of the cache; every slot is valid, since
  a camera the policy was trained with is required);
- state: normalised;
- prompt: tokenised;
- `model_batch`: the dict every policy takes (rgb, K, c2w, valid, state, tokens, token_mask); a
  blind policy's rgb is MID_GREY in every pixel of every view, whatever it was given, with K and
  c2w untouched (training and serving both pass here, so a blind policy never sees an image); a
  stateless policy's state is zeros, the same way.
Training reads views already converted (the cache's rgb, K and c2w, written by the same
convert_view), and applies the state, action and prompt steps here to the dataset's columns.

Output group: actions unnormalised.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cache_schemas.camera import ImageTransform
from cache_schemas.frames import convert_view
from cache_schemas.observation import MID_GREY, Observation

STATE_KEY = "observation.state"  # the LeRobot features (and the keys of the normalisation stats)
ACTION_KEY = "action"
NORM_EPS = 1e-8  # LeRobot's MEAN_STD normalisation: (x - mean) / (std + eps)

Tokenizer = Callable[[list[str]], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Normalisation:
    mean: np.ndarray  # (D,) float32
    std: np.ndarray  # (D,) float32

    @classmethod
    def from_dataset(cls, stats: dict | None, key: str, values: np.ndarray) -> Normalisation:
        """The dataset's own statistics of `key` (meta/stats.json), or those of `values` when it has none."""
        if stats and key in stats and "mean" in stats[key] and "std" in stats[key]:
            mean, std = np.asarray(stats[key]["mean"], np.float32), np.asarray(stats[key]["std"], np.float32)
        else:
            mean, std = values.mean(0).astype(np.float32), values.std(0).astype(np.float32)
        return cls(mean.reshape(-1), std.reshape(-1))

    @classmethod
    def from_dict(cls, d: dict) -> Normalisation:
        return cls(np.asarray(d["mean"], np.float32), np.asarray(d["std"], np.float32))

    def as_dict(self) -> dict[str, list[float]]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    def normalise(self, values: np.ndarray) -> np.ndarray:
        return ((np.asarray(values, np.float32) - self.mean) / (self.std + NORM_EPS)).astype(np.float32)

    def unnormalise(self, values: np.ndarray) -> np.ndarray:
        return (np.asarray(values, np.float32) * (self.std + NORM_EPS) + self.mean).astype(np.float32)


@dataclass(frozen=True)
class CameraConvention:
    name: str
    cache_from_pinhole: ImageTransform  # upright pinhole view -> the image as the cache stores it


def cameras_from_cache_attrs(attrs: dict) -> tuple[CameraConvention, ...]:
    """The cache's cameras in slot order, each with its stored-image transform."""
    conventions = attrs["conventions"]["cameras"]
    return tuple(CameraConvention(name, ImageTransform.parse(conventions[name]["cache_from_pinhole"])) for name in attrs["cameras"])


@dataclass(frozen=True)
class PolicyTransforms:
    cameras: tuple[CameraConvention, ...]
    image_size: int
    state: Normalisation
    action: Normalisation
    tokenizer: Tokenizer | None = None
    blind: bool = False  # the recipe's `blind`: every image replaced by MID_GREY
    stateless: bool = False  # the recipe's `stateless`: the state replaced by zeros

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    # -- input group --------------------------------------------------------------------------------

    def views(self, obs: Observation) -> dict[str, np.ndarray]:
        """The observation's cameras as the trained view layout: rgb (V, 3, S, S) uint8, K (V, 3, 3)
        and c2w (V, 4, 4) float32 of the stored images, valid (V,)."""
        converted = [
            convert_view(
                obs.images[c.name],
                None,
                obs.intrinsics[c.name],
                obs.extrinsics[c.name],
                ImageTransform.NONE,
                c.cache_from_pinhole,
                self.image_size,
            )
            for c in self.cameras
        ]
        return {
            "rgb": np.stack([v.rgb.transpose(2, 0, 1) for v in converted]),
            "K": np.stack([v.K for v in converted]).astype(np.float32),
            "c2w": np.stack([v.c2w for v in converted]).astype(np.float32),
            "valid": np.ones(len(converted), bool),
        }

    def states(self, raw: np.ndarray) -> np.ndarray:
        return self.state.normalise(raw)

    def prompts(self, texts: Sequence[str]) -> dict[str, np.ndarray]:
        """tokens (B, L) int64 and token_mask (B, L) bool; nothing while no policy has given its
        tokenizer (the training data before a policy is built reads everything else)."""
        if self.tokenizer is None:
            return {}
        tokens, token_mask = self.tokenizer(list(texts))
        return {"tokens": tokens, "token_mask": token_mask}

    def model_batch(self, rgb, K, c2w, valid, state, texts: Sequence[str]) -> dict[str, torch.Tensor]:
        """The tensors a policy takes, from views already in the trained layout (batched along axis
        0), normalised states and the task texts."""
        if self.blind:
            rgb = torch.full_like(rgb, MID_GREY) if torch.is_tensor(rgb) else np.full_like(rgb, MID_GREY)
        if self.stateless:
            state = torch.zeros_like(state) if torch.is_tensor(state) else np.zeros_like(state)
        arrays = {"rgb": rgb, "K": K, "c2w": c2w, "valid": valid, "state": state, **self.prompts(texts)}
        return {k: v if torch.is_tensor(v) else torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}

    def inputs(self, observations: Sequence[Observation]) -> dict[str, torch.Tensor]:
        """The whole input group: observations -> one model batch."""
        views = [self.views(o) for o in observations]
        stacked = {k: np.stack([v[k] for v in views]) for k in ("rgb", "K", "c2w", "valid")}
        state = self.states(np.stack([np.asarray(o.state, np.float32) for o in observations]))
        return self.model_batch(**stacked, state=state, texts=[o.prompt for o in observations])

    # -- training targets and the output group ------------------------------------------------------

    def actions(self, raw: np.ndarray) -> np.ndarray:
        return self.action.normalise(raw)

    def outputs(self, normalised_actions: torch.Tensor) -> np.ndarray:
        """(..., horizon, action_dim) model actions -> actions in the dataset's units, float32."""
        return self.action.unnormalise(normalised_actions.detach().float().cpu().numpy())
