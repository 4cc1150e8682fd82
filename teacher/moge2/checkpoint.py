"""Loading a released MoGe-2 `model.pt` (Hugging Face Ruicheng/moge-2-*) into `MoGe2Net`.

The file is MoGe's own torch file: a dict of `model_config` (plain data: the architecture) and
`model` (the state dict), read with `torch.load(weights_only=True)` (no code from the file runs;
upstream's `from_pretrained` reads it the same way) and memory-mapped, so describing a checkpoint
reads its header and not its weights.

The network is built from the file's own `model_config` (config.py checks it; a MoGe-1 file is
refused there). Every key of a built module must be present with its exact shape; the only keys
allowed beyond them are those of modules deliberately not built: `normal_head.*` (when the
model_config has a normal head) and `encoder.backbone.mask_token`. Anything else is an error
naming the key, never a partially random network in a cache (upstream loads with strict=False).
"""

from __future__ import annotations

import logging
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from teacher.weights import CheckpointError, check_keys, file_sha256

from .config import SKIPPED_HEADS, ModelConfigError, MoGe2Config
from .modules import IMAGENET_MEAN, IMAGENET_STD

log = logging.getLogger(__name__)

WEIGHTS_FILE = "model.pt"  # upstream from_pretrained's hf_hub_download filename
UNBUILT_PARAMETERS = ("encoder.backbone.mask_token",)
NORMALISATION_BUFFERS = {"encoder.image_mean": IMAGENET_MEAN, "encoder.image_std": IMAGENET_STD}


@dataclass(frozen=True)
class LoadReport:
    sha256: str
    config: MoGe2Config
    skipped: tuple[str, ...]  # keys of unbuilt modules, in file order


def read_checkpoint(path: str | Path) -> tuple[MoGe2Config, dict[str, torch.Tensor]]:
    """The file's checked model_config and its state dict (memory-mapped tensors)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"moge2 checkpoint not found: {path}" + (" (a folder without model.pt)" if path.is_dir() else ""))
    with path.open("rb") as f:
        head = f.read(16)
    if _looks_like_safetensors(head):
        raise CheckpointError(f"{path} is a safetensors file (another teacher's checkpoint?); MoGe-2 releases a torch file, model.pt")
    is_zip = zipfile.is_zipfile(path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True, mmap=is_zip)
    except pickle.UnpicklingError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{path}: refused by torch.load(weights_only=True), which runs no code from a file: {first}") from None
    except Exception as err:  # truncated, not a torch file at all, ...
        raise CheckpointError(f"{path} is not a readable torch checkpoint ({type(err).__name__}: {str(err).strip()[:200]})") from None
    if not isinstance(obj, dict) or "model_config" not in obj or "model" not in obj:
        keys = sorted(map(str, obj)) if isinstance(obj, dict) else type(obj).__name__
        raise CheckpointError(f"{path} is not a MoGe checkpoint: expected a dict with 'model_config' and 'model', found {keys}")
    try:
        config = MoGe2Config.from_model_config(obj["model_config"], f"{path}: model_config")
    except ModelConfigError as err:
        raise CheckpointError(str(err)) from None
    state = obj["model"]
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise CheckpointError(f"{path}: 'model' is not a state dict of named tensors")
    return config, state


def is_unbuilt(key: str, config: MoGe2Config) -> bool:
    if key in UNBUILT_PARAMETERS:
        return True
    return config.has_normal_head and any(key.startswith(head + ".") for head in SKIPPED_HEADS)


def check_state(path: Path, net_state: dict[str, Any], state: dict[str, torch.Tensor], config: MoGe2Config) -> tuple[str, ...]:
    """Raise CheckpointError on the first key that does not fit; return the skipped keys."""
    shapes = {name: tuple(t.shape) for name, t in state.items()}
    expected = {name: tuple(t.shape) for name, t in net_state.items()}
    skipped = check_keys(path, shapes, expected, lambda name: is_unbuilt(name, config), "a MoGe-2 checkpoint of this model_config")
    for name in net_state:
        if not state[name].is_floating_point():
            raise CheckpointError(f"{path}: key {name!r} is {state[name].dtype}, expected floating point")
    for name, values in NORMALISATION_BUFFERS.items():
        stored = state[name].float().reshape(-1)
        if stored.numel() != 3 or not torch.allclose(stored, torch.tensor(values), atol=1e-6):
            raise CheckpointError(f"{path}: {name} is {stored.tolist()}, expected ImageNet's {list(values)}")
    return skipped


def inspect_checkpoint(path: str | Path) -> LoadReport:
    """Check that a file fits the network its model_config describes (names, shapes) and hash it,
    building the network on the meta device and loading no weights."""
    from .model import MoGe2Net

    config, state = read_checkpoint(path)
    with torch.device("meta"):
        net_state = MoGe2Net(config).state_dict()
    skipped = check_state(Path(path), net_state, state, config)
    return LoadReport(sha256=file_sha256(Path(path)), config=config, skipped=skipped)


def load_checkpoint(path: str | Path):
    """(MoGe2Net in fp32 on the CPU, LoadReport); raises CheckpointError naming the first problem."""
    from .model import MoGe2Net

    path = Path(path)
    config, state = read_checkpoint(path)
    with torch.device("meta"):  # the checkpoint supplies every tensor; allocate nothing twice
        net = MoGe2Net(config)
    net_state = net.state_dict()
    skipped = check_state(path, net_state, state, config)
    tensors = {name: state[name].to(dtype=torch.float32, copy=True) for name in net_state}  # copy: off the file's mmap
    net.load_state_dict(tensors, strict=True, assign=True)
    report = LoadReport(sha256=file_sha256(path), config=config, skipped=skipped)
    log.info(
        "loaded moge2 checkpoint %s (sha256 %s, %s): %d tensors; skipped %d of unbuilt modules (%s)",
        path,
        report.sha256[:12],
        config.backbone,
        len(tensors),
        len(skipped),
        ", ".join(sorted({k.rsplit(".", 1)[0] if k in UNBUILT_PARAMETERS else k.split(".")[0] for k in skipped})) or "none",
    )
    return net, report


def save_checkpoint(net, path: str | Path, extra: dict[str, torch.Tensor] | None = None) -> Path:
    """Write `net` in the released layout ({"model_config", "model"}); `extra` adds tensors of
    unbuilt modules (tests use it to write a file that upstream loads completely)."""
    path = Path(path)
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    state.update(extra or {})
    torch.save({"model_config": net.config.as_dict(), "model": state}, path)
    return path


def _looks_like_safetensors(head: bytes) -> bool:
    """8-byte little-endian header length, then the JSON header."""
    return len(head) >= 9 and head[8:9] == b"{" and 0 < int.from_bytes(head[:8], "little") < (1 << 32)
