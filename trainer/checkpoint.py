"""Checkpoints: safetensors weights, safetensors optimiser moments, JSON state.

    OUT/checkpoints/step_0000500/
        model.safetensors       every parameter and buffer of the policy (point head included)
        optimizer.safetensors   AdamW state per parameter name: "<name>/exp_avg", ".../exp_avg_sq", ".../step"
        state.json              global step, stage and step within it, the recipe, the cache

The learning-rate schedule is a function of the step (schedule.py) and each step's randomness is
seeded by (seed, global step) (train.py), so these three files are the whole state of a run: a
resumed run repeats exactly what an uninterrupted one does. A checkpoint is written to a temporary
folder and renamed into place, so a folder that exists is complete.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, load_model, save_file, save_model

CHECKPOINTS = "checkpoints"


def checkpoint_dir(out: Path, global_step: int) -> Path:
    return Path(out) / CHECKPOINTS / f"step_{global_step:07d}"


def save_checkpoint(path: Path, policy: torch.nn.Module, optimizer: torch.optim.Optimizer | None, names: list[str], state: dict) -> Path:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_model(policy, str(tmp / "model.safetensors"))
    if optimizer is not None:
        save_file(optimizer_tensors(optimizer, names), str(tmp / "optimizer.safetensors"))
    (tmp / "state.json").write_text(json.dumps(state, indent=1))
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)
    return path


def optimizer_tensors(optimizer: torch.optim.Optimizer, names: list[str]) -> dict[str, torch.Tensor]:
    params = [p for group in optimizer.param_groups for p in group["params"]]
    if len(params) != len(names):
        raise ValueError("one name per optimised parameter expected")
    out = {}
    for name, p in zip(names, params, strict=True):
        for key, value in optimizer.state.get(p, {}).items():
            out[f"{name}/{key}"] = (value if torch.is_tensor(value) else torch.tensor(value)).detach().cpu().contiguous()
    return out


def load_optimizer(optimizer: torch.optim.Optimizer, names: list[str], path: Path) -> None:
    saved = load_file(str(Path(path) / "optimizer.safetensors"))
    state_dict = optimizer.state_dict()  # param_groups with integer ids, in `names` order
    state: dict[int, dict[str, torch.Tensor]] = {}
    for i, name in enumerate(names):
        entries = {key.split("/", 1)[1]: t for key, t in saved.items() if key.split("/", 1)[0] == name}
        if entries:
            state[i] = entries
    missing = [n for i, n in enumerate(names) if i not in state]
    if missing and len(missing) != len(names):
        raise ValueError(f"optimizer state of {path} lacks {len(missing)} parameters (e.g. {missing[0]})")
    state_dict["state"] = state
    optimizer.load_state_dict(state_dict)


def load_weights(policy: torch.nn.Module, path: Path) -> None:
    load_model(policy, str(Path(path) / "model.safetensors"), strict=True)


def read_state(path: Path) -> dict:
    return json.loads((Path(path) / "state.json").read_text())


def latest_checkpoint(out: Path) -> Path | None:
    found = sorted(p for p in (Path(out) / CHECKPOINTS).glob("step_*") if p.is_dir() and not p.name.endswith(".tmp") and (p / "state.json").is_file())
    return found[-1] if found else None


def prune_checkpoints(out: Path, keep: Path) -> None:
    """Delete the periodic checkpoints older than `keep`; the last one of each stage stays."""
    for p in (Path(out) / CHECKPOINTS).glob("step_*"):
        if not p.is_dir() or p == keep or p.name.endswith(".tmp"):
            continue
        try:
            complete = read_state(p).get("stage_complete", False)
        except (OSError, ValueError):
            complete = False
        if not complete and p.name < keep.name:
            shutil.rmtree(p, ignore_errors=True)


def save_inference_weights(path: Path, tensors: dict[str, torch.Tensor], metadata: dict) -> None:
    """Weights for inference (no point head). Tied tensors (pi0's token embedding and LM head) are
    stored once; the aliases are listed in the metadata."""
    seen: dict[tuple, str] = {}
    unique, aliases = {}, {}
    for name, t in tensors.items():
        key = (t.data_ptr(), tuple(t.shape), tuple(t.stride()), t.dtype)
        if t.numel() and key in seen:
            aliases[name] = seen[key]
            continue
        seen[key] = name
        unique[name] = t.detach().cpu().contiguous()
    tmp = Path(path).with_name(Path(path).name + ".tmp")  # renamed into place: a policy file that exists is whole
    save_file(unique, str(tmp), metadata={"g3vla": json.dumps(metadata), "aliases": json.dumps(aliases)})
    os.replace(tmp, path)
