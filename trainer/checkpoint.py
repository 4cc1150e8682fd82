"""Checkpoints: safetensors weights, safetensors optimiser moments, JSON state.

    OUT/checkpoints/step_0000500/
        model.safetensors       every parameter and buffer of the policy (point head included)
        optimizer.safetensors   AdamW state per parameter name: "<name>/exp_avg", ".../exp_avg_sq", ".../step"
        state.json              global step, stage and step within it, the recipe, the cache

    OUT/checkpoints/step_0000500/       a run sharded by FSDP (--fsdp) instead writes
        sharded/                torch.distributed.checkpoint: {"model", "optimizer"}, one file a rank
        state.json

The learning-rate schedule is a function of the step (schedule.py) and each step's randomness is
seeded by (seed, global step) (train.py), so these files are the whole state of a run: a
resumed run repeats exactly what an uninterrupted one does. Either kind resumes at any number of
ranks, sharded or not: torch.distributed.checkpoint reshards on load, and whole files are sharded
as they load. A checkpoint is written to a temporary folder and renamed into place (by rank 0,
once every rank has written), so a folder that exists is complete. Rank 0 alone writes whole files.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, load_model, save_file, save_model

from trainer.distributed import ONE_RANK, Ranks, barrier, is_sharded

CHECKPOINTS = "checkpoints"
SHARDED = "sharded"


def checkpoint_dir(out: Path, global_step: int) -> Path:
    return Path(out) / CHECKPOINTS / f"step_{global_step:07d}"


def save_checkpoint(
    path: Path, policy: torch.nn.Module, optimizer: torch.optim.Optimizer | None, names: list[str], state: dict, ranks: Ranks = ONE_RANK
) -> Path:
    """Called by every rank: a sharded policy writes its shards from each, otherwise rank 0 writes."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    if ranks.is_main:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    if is_sharded(policy):
        barrier()
        _save_sharded(tmp / SHARDED, policy, optimizer)
        barrier()
    elif ranks.is_main:
        save_model(policy, str(tmp / "model.safetensors"))
        if optimizer is not None:
            save_file(optimizer_tensors(optimizer, names), str(tmp / "optimizer.safetensors"))
    if ranks.is_main:
        (tmp / "state.json").write_text(json.dumps(state, indent=1))
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    barrier()
    return path


def _save_sharded(folder: Path, policy: torch.nn.Module, optimizer: torch.optim.Optimizer | None) -> None:
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import get_model_state_dict, get_optimizer_state_dict

    state = {"model": get_model_state_dict(policy)}
    if optimizer is not None:
        state["optimizer"] = get_optimizer_state_dict(policy, optimizer)
    dcp.save(state, checkpoint_id=str(folder))


def optimizer_tensors(optimizer: torch.optim.Optimizer, names: list[str]) -> dict[str, torch.Tensor]:
    params = [p for group in optimizer.param_groups for p in group["params"]]
    if len(params) != len(names):
        raise ValueError("one name per optimised parameter expected")
    out = {}
    for name, p in zip(names, params, strict=True):
        for key, value in optimizer.state.get(p, {}).items():
            out[f"{name}/{key}"] = (value if torch.is_tensor(value) else torch.tensor(value)).detach().cpu().contiguous()
    return out


def load_optimizer(optimizer: torch.optim.Optimizer, names: list[str], path: Path, policy: torch.nn.Module | None = None) -> None:
    """The optimiser state of checkpoint `path` into `optimizer` (over `policy`'s parameters `names`),
    from either kind of checkpoint into a sharded or a whole policy. A sharded checkpoint, or a
    sharded policy, goes through torch's state-dict API, which keys optimiser state by parameter
    name and shards or gathers it to fit the policy as it is now."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_optimizer_state_dict, set_optimizer_state_dict

    path = Path(path)
    if (path / SHARDED).is_dir():
        import torch.distributed.checkpoint as dcp

        state = {"optimizer": get_optimizer_state_dict(policy, optimizer)}
        dcp.load(state, checkpoint_id=str(path / SHARDED), no_dist=not torch.distributed.is_initialized())
        set_optimizer_state_dict(policy, optimizer, state["optimizer"])
        return
    moments = saved_moments(path, names)
    if policy is not None and is_sharded(policy):
        groups = [{**{k: v for k, v in g.items() if k != "params"}, "params": names} for g in optimizer.param_groups]
        set_optimizer_state_dict(
            policy, optimizer, {"state": moments, "param_groups": groups}, options=StateDictOptions(full_state_dict=True)
        )
        return
    state_dict = optimizer.state_dict()  # param_groups with integer ids, in `names` order
    state_dict["state"] = {i: moments[name] for i, name in enumerate(names) if name in moments}
    optimizer.load_state_dict(state_dict)


def saved_moments(path: Path, names: list[str]) -> dict[str, dict[str, torch.Tensor]]:
    """optimizer.safetensors of checkpoint `path` by parameter name ("<name>/exp_avg" -> [name]["exp_avg"]):
    every one of `names`, or none (a stage's first step saved no state)."""
    moments: dict[str, dict[str, torch.Tensor]] = {}
    for key, t in load_file(str(Path(path) / "optimizer.safetensors")).items():
        name, entry = key.split("/", 1)
        moments.setdefault(name, {})[entry] = t
    missing = [n for n in names if n not in moments]
    if missing and len(missing) != len(names):
        raise ValueError(f"optimizer state of {path} lacks {len(missing)} parameters (e.g. {missing[0]})")
    return moments


def load_weights(policy: torch.nn.Module, path: Path) -> None:
    """The weights of checkpoint `path` into a whole (not yet sharded) policy."""
    if (Path(path) / SHARDED).is_dir():
        import torch.distributed.checkpoint as dcp
        from torch.distributed.checkpoint.state_dict import get_model_state_dict, set_model_state_dict

        state = {"model": get_model_state_dict(policy)}
        dcp.load(state, checkpoint_id=str(Path(path) / SHARDED), no_dist=not torch.distributed.is_initialized())
        set_model_state_dict(policy, state["model"])
        return
    load_model(policy, str(Path(path) / "model.safetensors"), strict=True)


def full_state_dict(policy: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Every weight whole, on the CPU of rank 0 (called by every rank; gathers a sharded policy)."""
    if not is_sharded(policy):
        return policy.state_dict()
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    return get_model_state_dict(policy, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def read_state(path: Path) -> dict:
    return json.loads((Path(path) / "state.json").read_text())


def latest_checkpoint(out: Path) -> Path | None:
    found = sorted(
        p for p in (Path(out) / CHECKPOINTS).glob("step_*") if p.is_dir() and not p.name.endswith(".tmp") and (p / "state.json").is_file()
    )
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
