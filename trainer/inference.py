"""A trained policy that acts: `load_policy(path_or_run_dir, device)`.

    policy = load_policy("runs/libero-sim_depth", "cpu")
    policy.metadata                      # cameras, state_dim, action_dim, action_horizon, ...
    policy.infer(observation)            # {"actions": (action_horizon, action_dim) float32}
    policy.infer_batch([obs, ...], [seed or None, ...])   # one forward pass for many observations

An observation is a `cache_schemas.observation.Observation` (per camera the upright pinhole image,
its K and camera-to-world in OpenCV axes; the state as the dataset records it; the prompt); the
policy server decodes one from each request (serving/protocol.py). It goes through the policy's
`PolicyTransforms` (trainer/transforms.py: the conversion to the cache's stored image, state
normalisation, tokenisation), the model's `predict_action_chunk`, and the output transform
(action unnormalisation). A noise seed makes a request's actions reproducible whatever else shares
its batch: each row's initial flow-matching noise is drawn from its own generator.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cache_schemas.errors import G3VLAError
from cache_schemas.observation import Observation
from trainer.device import autocast, resolve_device
from trainer.policies import G3Policy, build_policy
from trainer.policy_file import PolicyFile, PolicyFileError, read_policy_file
from trainer.recipe import recipe_from_dict
from trainer.transforms import PolicyTransforms


def noise_from_seed(seed: int, horizon: int, action_dim: int) -> torch.Tensor:
    """The initial noise (horizon, action_dim) of a request with noise seed `seed`."""
    return torch.randn(horizon, action_dim, generator=torch.Generator().manual_seed(int(seed)))


class TrainedPolicy:
    def __init__(self, model: G3Policy, transforms: PolicyTransforms, file: PolicyFile, device: torch.device):
        self.model, self.transforms, self.file, self.device = model, transforms, file, device
        spec = file.spec
        self.metadata: dict[str, Any] = {
            "policy": file.metadata["policy"],
            "recipe": file.metadata["recipe"]["name"],
            "source": str(file.path),
            "cameras": list(spec.cameras),
            "state_dim": spec.state_dim,
            "action_dim": spec.action_dim,
            "action_horizon": spec.chunk_size,
            "fps": spec.fps,
            "image_size": spec.image_size,
            "image_conventions": file.metadata["image"],
        }

    def model_inputs(self, observations: Sequence[Observation]) -> dict[str, torch.Tensor]:
        """The model batch of `observations`, on the policy's device (the input group)."""
        return {k: v.to(self.device) for k, v in self.transforms.inputs(observations).items()}

    def _noise(self, seeds: Sequence[int | None]) -> torch.Tensor:
        spec = self.file.spec
        rows = [
            noise_from_seed(s, spec.chunk_size, spec.action_dim) if s is not None else torch.randn(spec.chunk_size, spec.action_dim)
            for s in seeds
        ]
        return torch.stack(rows).to(self.device)

    def infer_batch(self, observations: Sequence[Observation], noise_seeds: Sequence[int | None] | None = None) -> list[dict[str, Any]]:
        """One forward pass for all observations; one {"actions": (horizon, action_dim)} each."""
        seeds = list(noise_seeds) if noise_seeds is not None else [None] * len(observations)
        batch = self.model_inputs(observations)
        with autocast(self.device, self.file.metadata["recipe"]["precision"]):
            actions = self.model.predict_action_chunk(batch, noise=self._noise(seeds))
        return [{"actions": a} for a in self.transforms.outputs(actions)]

    def infer(self, observation: Observation, noise_seed: int | None = None) -> dict[str, Any]:
        return self.infer_batch([observation], [noise_seed])[0]

    def warm_up(self) -> None:
        """One forward pass on a blank observation: the first request then pays no lazy imports
        or allocator growth."""
        spec = self.file.spec
        s = spec.image_size
        K = np.array([[s, 0.0, s / 2], [0.0, s, s / 2], [0.0, 0.0, 1.0]])
        blank = Observation(
            images={c: np.zeros((s, s, 3), np.uint8) for c in spec.cameras},
            intrinsics={c: K for c in spec.cameras},
            extrinsics={c: np.eye(4) for c in spec.cameras},
            state=self.transforms.state.mean,
            prompt="",
        )
        self.infer(blank, noise_seed=0)


def load_policy(path_or_run_dir: Path | str, device: str = "cpu") -> TrainedPolicy:
    """The policy of a `g3vla-train --out` folder (or its policy.safetensors) on `device`."""
    file = read_policy_file(Path(path_or_run_dir))
    dev = resolve_device(device)
    recipe = recipe_from_dict(file.metadata["recipe"], f"{file.path} (recipe)")
    model = build_policy(recipe, file.spec)
    if model.tokenizer.name != file.metadata["tokenizer"]["name"]:
        raise PolicyFileError(
            f"{file.path} was trained with tokenizer {file.metadata['tokenizer']['name']!r}, "
            f"but its policy now builds {model.tokenizer.name!r}"
        )
    missing, unexpected = model.load_state_dict(file.tensors, strict=False)
    missing = [k for k in missing if not k.startswith("point_head.")]  # training-only, never saved
    if missing or unexpected:
        raise PolicyFileError(
            f"{file.path} does not fit its {recipe.policy} policy: {len(missing)} missing and {len(unexpected)} unexpected weights "
            f"(e.g. {(missing or unexpected)[0]})"
        )
    model.to(dev).eval()
    try:
        policy = TrainedPolicy(model, file.transforms(model.tokenizer), file, dev)
    except KeyError as exc:
        raise G3VLAError(f"{file.path}: policy metadata lacks {exc}") from None
    policy.warm_up()
    return policy
