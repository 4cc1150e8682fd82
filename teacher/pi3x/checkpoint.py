"""Loading the released pi3X `model.safetensors` (Hugging Face yyfz233/Pi3X) into `Pi3XNet`.

Every key of a built module must be present with the exact shape; a checkpoint that does not fit
is an error, never a partially random network in a cache (docs/design.md, Teachers).

The unbuilt modules are those of yyfz/Pi3 @ 9fa3ddb, pi3/models/pi3x.py that the cache does not
need: the camera decoder/head, the metric token/decoder/head, and the multimodal depth encoder,
depth embedding, ray embedding and pose-injection blocks. `image_mean`/`image_std` are upstream's
normalisation buffers; Pi3XNet uses the same constants, so they are only checked.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open

from teacher.weights import CheckpointError, check_keys, file_sha256

from .model import IMAGENET_MEAN, IMAGENET_STD, Pi3XNet

log = logging.getLogger(__name__)

# Top-level names (a parameter, or a module whose keys start with "<name>.") of unbuilt modules.
UNBUILT_MODULES = (
    "camera_decoder",
    "camera_head",
    "metric_token",
    "metric_decoder",
    "metric_head",
    "depth_encoder",
    "depth_emb",
    "ray_embed",
    "pose_inject_blk",
)
NORMALISATION_BUFFERS = {"image_mean": IMAGENET_MEAN, "image_std": IMAGENET_STD}


@dataclass(frozen=True)
class LoadReport:
    sha256: str
    skipped: tuple[str, ...]  # keys of unbuilt modules, in file order


def is_unbuilt(key: str) -> bool:
    return any(key == name or key.startswith(name + ".") for name in UNBUILT_MODULES)


def inspect_checkpoint(net: Pi3XNet, path: str | Path) -> LoadReport:
    """Check that a safetensors file fits `net` (names, shapes, normalisation buffers) and hash it,
    loading no weights: what a Ray driver needs to describe the teacher its workers will load.
    Raises CheckpointError naming the first problem found."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"pi3X checkpoint not found: {path}")
    expected = {name: tuple(t.shape) for name, t in net.state_dict().items()}
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            keys = list(f.keys())
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in keys}
            check_keys(path, shapes, expected, lambda k: k in NORMALISATION_BUFFERS or is_unbuilt(k), "the pi3X checkpoint")
            for name, values in NORMALISATION_BUFFERS.items():
                if name in keys:
                    _check_normalisation(path, name, f.get_tensor(name), values)
    except SafetensorError as err:
        raise CheckpointError(f"{path} is not a complete safetensors file: {err}") from err
    return LoadReport(sha256=file_sha256(path), skipped=tuple(k for k in keys if is_unbuilt(k)))


def load_checkpoint(net: Pi3XNet, path: str | Path) -> LoadReport:
    """Fill `net` (which may live on the meta device) from a safetensors file, in fp32 on CPU.

    Parameters are replaced by the loaded tensors (load_state_dict with assign=True), so a net built
    under torch.device("meta") costs no memory before loading. Raises CheckpointError naming the
    first problem found.
    """
    report = inspect_checkpoint(net, path)
    path = Path(path)
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            tensors = {name: f.get_tensor(name).to(torch.float32) for name in net.state_dict()}
    except SafetensorError as err:
        raise CheckpointError(f"{path} is not a complete safetensors file: {err}") from err
    net.load_state_dict(tensors, strict=True, assign=True)
    log.info(
        "loaded pi3X checkpoint %s (sha256 %s): %d tensors; skipped %d of unbuilt modules (%s)",
        path,
        report.sha256[:12],
        len(tensors),
        len(report.skipped),
        ", ".join(sorted({k.split(".")[0] for k in report.skipped})) or "none",
    )
    return report


def _check_normalisation(path: Path, name: str, stored: torch.Tensor, values: tuple[float, ...]) -> None:
    reference = torch.tensor(values, dtype=torch.float32)
    if stored.numel() != 3 or not torch.allclose(stored.float().reshape(3), reference, atol=1e-6):
        raise CheckpointError(f"{path}: {name} is {stored.flatten().tolist()}, expected ImageNet's {list(values)}")
