"""What every learned teacher shares about its weights: the options that name them, where a
checkpoint comes from (a file, a Hub snapshot folder, or hf://REPO[@REVISION]), its sha256 and
licence, and seeded random weights for tests.

A checkpoint never loads partially: a file that does not fit its network is a CheckpointError
naming the first problem, before any shard is built (docs/design.md, Teachers).
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from cache_schemas.errors import TeacherError
from teacher.base import TeacherOption

if TYPE_CHECKING:  # naming a teacher (its plugin, for the command line) does not import torch
    from torch import nn

CHECKPOINT = TeacherOption(
    "checkpoint",
    "learned teachers: the released weights, as a file, a Hub snapshot folder, or hf://REPO[@REVISION] (downloaded with huggingface_hub).",
    kind="checkpoint",
)
RANDOM_INIT = TeacherOption(
    "random_init", "learned teachers with seeded random weights (tests and benchmarks only; the cache says so).", kind="flag", default=False
)
TEACHER_SIZE = TeacherOption(
    "teacher_size",
    "learned teachers' configuration with --random-init (tiny: for tests).",
    kind="choice",
    default="full",
    choices=("full", "tiny"),
)

HUB_PREFIX = "hf://"
# How huggingface_hub lays out its cache: .../models--ORG--NAME/snapshots/REVISION/
_SNAPSHOT = re.compile(r"models--(?P<org>[^/]+?)--(?P<name>[^/]+)/snapshots/(?P<revision>[0-9a-f]+)$")


class CheckpointError(TeacherError, ValueError):
    """The checkpoint is missing, unreadable, of another teacher, or does not fit the network."""


@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint on this machine: a file or a Hub snapshot folder, and which Hub repo it is."""

    path: Path
    repo_id: str | None = None
    revision: str | None = None

    def file(self, name: str) -> Path:
        """The checkpoint's file `name`: the path itself when it is a file, else that file in the folder."""
        return self.path / name if self.path.is_dir() else self.path


def parse_hub(text: str) -> tuple[str, str | None] | None:
    """(repo id, revision) of `hf://ORG/NAME[@REVISION]`; None for a local path."""
    if not text.startswith(HUB_PREFIX):
        return None
    repo, _, revision = text.removeprefix(HUB_PREFIX).partition("@")
    if repo.count("/") != 1 or not all(repo.split("/")):
        raise CheckpointError(f"checkpoint {text!r}: expected hf://ORG/NAME[@REVISION]")
    return repo, revision or None


def resolve_checkpoint(text: str | Path, teacher: str, files: tuple[str, ...]) -> Checkpoint:
    """The checkpoint `text` names, on this machine. `files` are the names the teacher reads from a
    Hub repo (only those are downloaded). Without a network, an hf:// checkpoint is one line that
    says how to fetch it by hand."""
    hub = parse_hub(str(text))
    if hub is None:
        path = Path(text).expanduser()
        if not path.exists():
            raise CheckpointError(f"{teacher} checkpoint not found: {path}")
        match = _SNAPSHOT.search(str(path.resolve() if path.is_dir() else path.resolve().parent))
        if match is None:
            return Checkpoint(path)
        return Checkpoint(path, f"{match['org']}/{match['name']}", match["revision"])
    repo_id, revision = hub
    from huggingface_hub import snapshot_download

    try:
        folder = snapshot_download(repo_id, revision=revision, allow_patterns=list(files))
    except Exception as exc:  # offline, unknown repo, gated: the reason goes into the one line
        fetch = f"hf download {repo_id}{f' --revision {revision}' if revision else ''} {' '.join(files)} --local-dir DIR"
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"cannot download {text} ({reason}); on a machine with a network run `{fetch}` and pass --checkpoint DIR"
        ) from None
    match = _SNAPSHOT.search(str(Path(folder).resolve()))
    return Checkpoint(Path(folder), repo_id, revision or (match["revision"] if match else None))


def check_keys(
    path: Path,
    stored: Mapping[str, Sequence[int]],
    expected: Mapping[str, Sequence[int]],
    is_skipped: Callable[[str], bool],
    what: str,
    prefix: str = "",
) -> tuple[str, ...]:
    """Every key of `expected` (the network's names and shapes) is in `stored` with its shape, and
    every other stored key is one `is_skipped` allows; else a CheckpointError naming the first that
    is not, in `what`'s words. Keys are compared without `prefix` (a checkpoint that stores the
    network under `prefix`) and named with it. Returns the skipped keys, in `stored`'s order."""
    for name, shape in expected.items():
        if name not in stored:
            raise CheckpointError(f"{path}: missing key {prefix + name!r} (shape {list(shape)}); not {what}?")
        if tuple(stored[name]) != tuple(shape):
            raise CheckpointError(f"{path}: key {prefix + name!r} has shape {list(stored[name])}, the network expects {list(shape)}")
    skipped = tuple(name for name in stored if name not in expected)
    for name in skipped:
        if not is_skipped(name):
            raise CheckpointError(f"{path}: unexpected key {prefix + name!r}; not {what} this code follows")
    return skipped


def file_sha256(path: Path, chunk_bytes: int = 1 << 24) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        while chunk := f.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()


def spread_init_(module: nn.Module, seed: int) -> nn.Module:
    """Seeded random weights with a spread that lets a wiring error show in a parity test: no
    parameter is left at zero or one, so every layer, norm scale and bias changes the output.

    Matrices and kernels: N(0, 1 / fan_in), which keeps activations at unit scale through a deep
    network. Learned tokens and position tables (leading axis 1): N(0, 0.5^2). Vectors: scales
    (names ending in `weight`, `gamma` or `scale`) 1 + N(0, 0.1^2), everything else N(0, 0.1^2).
    """
    import torch

    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            noise = torch.randn(p.shape, generator=generator, dtype=torch.float32)
            if p.ndim >= 2 and p.shape[0] == 1:
                value = 0.5 * noise
            elif p.ndim >= 2:
                value = noise / math.sqrt(p[0].numel())
            elif name.rsplit(".", 1)[-1] in ("weight", "gamma", "scale"):
                value = 1.0 + 0.1 * noise
            else:
                value = 0.1 * noise
            p.copy_(value)
    return module
