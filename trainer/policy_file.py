"""`policy.safetensors`: everything a trained policy needs to act, in one file.

The tensors are the policy's weights without the training-only point head (tied tensors stored
once, trainer/checkpoint.py). The safetensors metadata key `g3vla` holds one JSON document:

    format, format_version   "g3vla_policy", 1: a reader refuses any other
    policy, recipe           the policy's name and the whole recipe it was built from
    data_spec                cameras, state_dim, action_dim, chunk_size (= action horizon), image_size, fps
    image                    the cache's image conventions: pixel centre, camera frame, and per camera
                             `cache_from_pinhole` (upright pinhole view -> the stored training image)
                             and its handedness, from the cache attribute `conventions.cameras`
    normalisation            state and action mean/std (LeRobot MEAN_STD, the dataset's statistics)
    tokenizer                name ("bytes", or the Hugging Face tokenizer's name or path) and max_length
    trained_on               the cache path, the dataset's repo_id and fingerprint (for the record)

One function writes it, `trainer.train.save_policy`, for a run's end and for its checkpoints alike.
`read_policy_file` turns every way a file can be unusable (missing, truncated, not safetensors,
no metadata, another format version) into one G3VLAError line.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from cache_schemas.camera import ImageTransform
from cache_schemas.errors import G3VLAError
from trainer.checkpoint import save_inference_weights
from trainer.data_spec import DataSpec
from trainer.transforms import ACTION_KEY, STATE_KEY, CameraConvention, Normalisation, PolicyTransforms

POLICY_FILE = "policy.safetensors"
FORMAT = "g3vla_policy"
FORMAT_VERSION = 1
METADATA_KEY = "g3vla"
_REQUIRED = ("policy", "recipe", "data_spec", "image", "normalisation", "tokenizer")


class PolicyFileError(G3VLAError):
    """A policy file that cannot be loaded."""


def policy_metadata(recipe, data, policy) -> dict[str, Any]:
    """The metadata of a policy trained with `recipe` on `data` (a CacheTrainingDataset)."""
    conventions = data.attrs["conventions"]
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "policy": recipe.policy,
        "recipe": recipe.as_dict(),
        "data_spec": {**dataclasses.asdict(data.spec), "cameras": list(data.spec.cameras)},
        "image": {
            "pixel_centre": conventions["pixel_centre"],
            "camera_frame": conventions["camera_frame"],
            "cameras": {
                c.name: {"cache_from_pinhole": c.cache_from_pinhole.value, "handedness": c.cache_from_pinhole.handedness}
                for c in data.transforms.cameras
            },
        },
        "normalisation": {STATE_KEY: data.transforms.state.as_dict(), ACTION_KEY: data.transforms.action.as_dict()},
        "tokenizer": {"name": policy.tokenizer.name, "max_length": policy.tokenizer.max_length},
        "trained_on": {
            "cache": str(Path(data.cache_path).resolve()),
            "repo_id": data.attrs["dataset"].get("repo_id"),
            "fingerprint": data.attrs["dataset"]["fingerprint"],
        },
    }


def write_policy_file(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, Any]) -> None:
    """`tensors`: the policy's inference weights (G3Policy.inference_state_dict)."""
    save_inference_weights(Path(path), tensors, metadata)


@dataclass(frozen=True)
class PolicyFile:
    path: Path
    metadata: dict[str, Any]
    tensors: dict[str, torch.Tensor]  # aliases of tied tensors restored

    @property
    def spec(self) -> DataSpec:
        d = self.metadata["data_spec"]
        return DataSpec(
            cameras=tuple(d["cameras"]),
            state_dim=d["state_dim"],
            action_dim=d["action_dim"],
            chunk_size=d["chunk_size"],
            image_size=d["image_size"],
            fps=d["fps"],
        )

    def transforms(self, tokenizer) -> PolicyTransforms:
        cams = self.metadata["image"]["cameras"]
        norm = self.metadata["normalisation"]
        return PolicyTransforms(
            cameras=tuple(CameraConvention(name, ImageTransform.parse(cams[name]["cache_from_pinhole"])) for name in self.spec.cameras),
            image_size=self.spec.image_size,
            state=Normalisation.from_dict(norm[STATE_KEY]),
            action=Normalisation.from_dict(norm[ACTION_KEY]),
            tokenizer=tokenizer,
            blind=self.metadata["recipe"].get("blind", False),  # files from before a switch have no such key
            stateless=self.metadata["recipe"].get("stateless", False),
        )


def resolve_policy_path(path_or_run_dir: Path) -> Path:
    path = Path(path_or_run_dir)
    if path.is_dir():
        path = path / POLICY_FILE
        if not path.is_file():
            raise PolicyFileError(f"{path.parent} holds no {POLICY_FILE} (is it a finished g3vla-train --out folder?)")
    elif not path.is_file():
        raise PolicyFileError(f"no policy at {path} (give a g3vla-train --out folder or its {POLICY_FILE})")
    return path


def read_policy_file(path_or_run_dir: Path) -> PolicyFile:
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = resolve_policy_path(path_or_run_dir)
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = f.metadata() or {}
        tensors = load_file(str(path))
    except Exception as exc:  # noqa: BLE001 -- safetensors raises several types for a bad file
        detail = " ".join(str(exc).split())[:160]
        raise PolicyFileError(
            f"{path} is not a readable safetensors file (truncated or corrupt?): {type(exc).__name__}: {detail}"
        ) from None
    if METADATA_KEY not in raw:
        raise PolicyFileError(f"{path} has no g3vla policy metadata (not written by g3vla-train, or by a version before the policy format)")
    try:
        metadata = json.loads(raw[METADATA_KEY])
        aliases = json.loads(raw.get("aliases", "{}"))
    except json.JSONDecodeError:
        raise PolicyFileError(f"{path}: its g3vla metadata is not valid JSON") from None
    if metadata.get("format") != FORMAT or metadata.get("format_version") != FORMAT_VERSION:
        raise PolicyFileError(
            f"{path} is policy format {metadata.get('format')!r} version {metadata.get('format_version')}; "
            f"this tool reads {FORMAT!r} version {FORMAT_VERSION}"
        )
    missing = [k for k in _REQUIRED if k not in metadata]
    if missing:
        raise PolicyFileError(f"{path}: policy metadata lacks {', '.join(missing)}")
    for name, target in aliases.items():
        tensors[name] = tensors[target]
    return PolicyFile(path=path, metadata=metadata, tensors=tensors)
