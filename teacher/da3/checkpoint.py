"""Loading a released Depth Anything 3 checkpoint (a Hub folder: config.json, model.safetensors).

Upstream's `DepthAnything3` (api.py) is a PyTorchModelHubMixin that holds the network as
`self.model`: its save_pretrained writes config.json with its init arguments,
`{"model_name": "da3-small"}`, and model.safetensors with safetensors' save_model, so every key is
`model.` + DepthAnything3Net's name and tied tensors are stored once (save_model keeps the
alphabetically first name of a shared tensor and drops the others). The one tie in the presets is
DualDPT's shared aux LayerNorm (see dualdpt.py): `head.scratch.output_conv2_aux.{0..3}.2.{weight,
bias}`; an alias that is missing is filled from the one that is there.

Every key of a built module must be present with the exact shape; the keys of the unbuilt modules
(UNBUILT_MODULES) are skipped; any other key is an error: a checkpoint that does not fit is one
CheckpointError naming the first problem, never a partially random network in a cache.
"""

from __future__ import annotations

import json
import logging
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from torch import nn

from teacher.weights import CheckpointError, check_keys, file_sha256

from .config import MODEL_NAMES, UNSUPPORTED_MODEL_NAMES

log = logging.getLogger(__name__)

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
FILES = (CONFIG_FILE, WEIGHTS_FILE)
PREFIX = "model."  # DepthAnything3 holds DepthAnything3Net as `model`
# DepthAnything3Net's modules that are not built (the giant preset's 3D Gaussian head and adapter).
UNBUILT_MODULES = ("gs_head", "gs_adapter")


@dataclass(frozen=True)
class LoadReport:
    preset: str
    sha256: str
    skipped: tuple[str, ...]  # keys of unbuilt modules, in file order
    filled_aliases: tuple[str, ...]  # tied names the file leaves out, filled from their twin


def checkpoint_files(path: str | Path) -> tuple[Path, Path]:
    """(config.json, model.safetensors) of a checkpoint folder, or of the folder holding a
    model.safetensors that is named directly."""
    path = Path(path)
    if path.is_dir():
        return path / CONFIG_FILE, path / WEIGHTS_FILE
    if not path.exists():
        raise CheckpointError(f"da3 checkpoint not found: {path}")
    if path.suffix != ".safetensors":
        raise CheckpointError(
            f"{path} is not a Depth Anything 3 checkpoint: "
            f"expected a Hub folder holding {CONFIG_FILE} and {WEIGHTS_FILE} (depth-anything/DA3-*)"
        )
    return path.parent / CONFIG_FILE, path


def read_preset(config_path: Path, expected: str | None = None) -> str:
    """The preset config.json names; `expected` (our --da3-preset), when given, must agree."""
    if not config_path.is_file():
        raise CheckpointError(
            f"{config_path} is missing: "
            f"a Depth Anything 3 checkpoint is a Hub folder with {CONFIG_FILE} (naming the model) and {WEIGHTS_FILE}"
        )
    try:
        config = json.loads(config_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{config_path} is not readable JSON: {err}") from err
    # One key read, not a schema of the file: huggingface_hub's mixin writes the init's defaults and
    # any JSON-able keyword arguments it was given, which DepthAnything3 takes and ignores, so a
    # loadable config.json may hold keys beside model_name.
    name = config.get("model_name") if isinstance(config, dict) else None
    if not isinstance(name, str):
        raise CheckpointError(
            f'{config_path} names no model_name; not a Depth Anything 3 checkpoint (its config.json reads {{"model_name": "da3-large"}})'
        )
    if name in UNSUPPORTED_MODEL_NAMES:
        raise CheckpointError(
            f"{config_path}: model {name!r} is not supported; the da3 teacher builds the any-view models {', '.join(MODEL_NAMES.values())}"
        )
    preset = next((p for p, n in MODEL_NAMES.items() if n == name), None)
    if preset is None:
        raise CheckpointError(f"{config_path}: unknown model_name {name!r}; expected one of {', '.join(MODEL_NAMES.values())}")
    if expected is not None and expected != preset:
        raise CheckpointError(f"{config_path} names {name!r} but --da3-preset is {expected!r}; leave --da3-preset unset or make them agree")
    return preset


def is_unbuilt(name: str) -> bool:
    return any(name == m or name.startswith(m + ".") for m in UNBUILT_MODULES)


def alias_groups(net: nn.Module) -> list[list[str]]:
    """State-dict names that are one tensor (a module shared by several parents), sorted; found by
    parameter identity, so this works on the meta device."""
    groups: dict[int, list[str]] = defaultdict(list)
    for name, p in net.named_parameters(remove_duplicate=False):
        groups[id(p)].append(name)
    for name, b in net.named_buffers(remove_duplicate=False):
        groups[id(b)].append(name)
    return [sorted(names) for names in groups.values() if len(names) > 1]


def _expected(net: nn.Module) -> dict[str, tuple[int, ...]]:
    return {name: tuple(t.shape) for name, t in net.state_dict().items()}


def inspect_checkpoint(net: nn.Module, path: str | Path, preset: str | None = None) -> LoadReport:
    """Check that a checkpoint fits `net` (config.json's preset, names, shapes) and hash its
    weights, loading none: what a Ray driver needs to describe the teacher its workers load.
    `net` may live on the meta device; `preset`, when given, must be config.json's."""
    config_path, weights = checkpoint_files(path)
    found = read_preset(config_path, preset)
    built = getattr(getattr(net, "config", None), "preset", found)
    if built != found:
        raise CheckpointError(f"{config_path} names the {found} preset, the network was built as {built}")
    if not weights.is_file():
        raise CheckpointError(f"{weights} is missing: a Depth Anything 3 checkpoint folder holds {CONFIG_FILE} and {WEIGHTS_FILE}")
    expected = _expected(net)
    try:
        with safe_open(str(weights), framework="pt", device="cpu") as f:
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except SafetensorError as err:
        raise CheckpointError(f"{weights} is not a complete safetensors file: {err}") from err
    filled = _check_keys(weights, shapes, expected, alias_groups(net))
    skipped = tuple(k for k in shapes if is_unbuilt(k.removeprefix(PREFIX)))
    return LoadReport(preset=found, sha256=file_sha256(weights), skipped=skipped, filled_aliases=filled)


def load_checkpoint(net: nn.Module, path: str | Path, preset: str | None = None) -> LoadReport:
    """Fill `net` (which may live on the meta device) from the checkpoint, in fp32 on the CPU.

    Parameters are replaced by the loaded tensors (load_state_dict with assign=True); tied names
    get the same tensor, so the tie survives. Raises CheckpointError naming the first problem.
    """
    report = inspect_checkpoint(net, path, preset)
    _, weights = checkpoint_files(path)
    twin = {name: group for group in alias_groups(net) for name in group}
    tensors: dict[str, torch.Tensor] = {}
    try:
        with safe_open(str(weights), framework="pt", device="cpu") as f:
            present = set(f.keys())
            for name in _expected(net):
                if name in tensors:
                    continue
                names = twin.get(name, [name])
                stored = next(n for n in names if PREFIX + n in present)
                value = f.get_tensor(PREFIX + stored).to(torch.float32)
                tensors.update(dict.fromkeys(names, value))
    except SafetensorError as err:
        raise CheckpointError(f"{weights} is not a complete safetensors file: {err}") from err
    net.load_state_dict(tensors, strict=True, assign=True)
    log.info(
        "loaded DA3 checkpoint %s (%s, sha256 %s): %d tensors; %d tied names filled; skipped %d of unbuilt modules (%s)",
        weights, report.preset, report.sha256[:12], len(tensors), len(report.filled_aliases), len(report.skipped),
        ", ".join(sorted({k.removeprefix(PREFIX).split(".")[0] for k in report.skipped})) or "none",
    )  # fmt: skip
    return report


def _check_keys(
    path: Path, shapes: dict[str, tuple[int, ...]], expected: dict[str, tuple[int, ...]], groups: list[list[str]]
) -> tuple[str, ...]:
    """Check the stored keys against the network; return the tied names filled from a twin."""
    if not any(k.startswith(PREFIX + "backbone.") for k in shapes):
        sample = ", ".join(list(shapes)[:3]) or "none"
        raise CheckpointError(f"{path} is not a Depth Anything 3 checkpoint: no {PREFIX}backbone.* keys (its first keys: {sample})")
    outside = next((k for k in shapes if not k.startswith(PREFIX)), None)
    if outside is not None:
        raise CheckpointError(f"{path}: unexpected key {outside!r}; not a checkpoint of the DA3 preset this code follows")
    names = {k.removeprefix(PREFIX): shape for k, shape in shapes.items()}
    filled: list[str] = []
    for group in groups:  # safetensors stores a tied tensor under one of its names
        present = [n for n in group if n in names]
        for name in group:
            if present and name not in names:
                names[name] = names[present[0]]
                filled.append(PREFIX + name)
    check_keys(path, names, expected, is_unbuilt, "a checkpoint of the DA3 preset", prefix=PREFIX)
    return tuple(filled)


__all__ = ["CheckpointError", "FILES", "LoadReport", "checkpoint_files", "inspect_checkpoint", "load_checkpoint", "read_preset"]
