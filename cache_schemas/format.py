"""Cache format version 2 (docs/design.md, "Cache format"): create, open and validate.

A cache is a Zarr v3 group. Row n of every per-frame array is LeRobot global index n. Every
per-frame array is sharded by S frames along axis 0, so shard s of every array is one object and
parallel writers of different shards never touch the same object.

Version 2 adds checksums: every chunk carries a crc32c (zarr's `crc32c` codec after blosc; the
shard index has its own), and the checksum table `chunk_crc32c` keeps a copy of each chunk's crc
outside its shard file, so a shard copied in from another cache is caught too
(cache_schemas/checksums.py). Version 1 caches are refused with the command that rebuilds them:
their bytes cannot be checked, and a cache is derived data that the build reproduces exactly.
"""

from __future__ import annotations

import atexit
import datetime as _dt
import functools
import json
import os
import re
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec

from cache_schemas.checksums import CHECKSUMS, COLUMNS_ATTR, SEAL_KEY_ATTR, SEALS, check_one_chunk_arrays, layout_of, seal_key
from cache_schemas.errors import CacheError
from cache_schemas.zarr_exit import stop_zarr_io_thread

SCHEMA_NAME = "g3vla_cache"
SCHEMA_VERSION = 2
RESOLUTION = 224
# The channels of `targets`, in order; every component indexes them through these names.
CHANNELS = ("ray_x", "ray_y", "log_z", "conf_logit")
RAY_X, RAY_Y, LOG_Z, CONF_LOGIT = (CHANNELS.index(c) for c in CHANNELS)
RAY = slice(RAY_X, RAY_Y + 1)
DEFAULT_TAU = 0.1
# What log_z is the log of (attribute conventions.depth_kind): metric planar depth in metres (the
# simulator), or a teacher's own non-metric local log depth (pi3X). Only metric depth supports the
# cross-view agreement check (camera contract rule 5).
METRIC_DEPTH = "planar_z_metres"
TEACHER_DEPTH = "teacher_log_depth"
DEPTH_KINDS = (METRIC_DEPTH, TEACHER_DEPTH)
ATTRS_KEY = "g3vla_cache"
# A build holds an flock on this file inside the cache folder; it is not a Zarr object.
LOCK_FILE = ".build.lock"
# The teacher's speed on each build run (cache_schemas/build_times.py); not a Zarr object either.
BUILD_TIMES_FILE = "build_times.json"
_FLOAT16_EXPONENT = 0x7C00
STAGING_SUFFIX = ".creating"  # beside the cache while its skeleton is built: <name>.creating-<pid>
# atexit runs the last-registered handler first, so this runs before the one zarr registered on import.
atexit.register(stop_zarr_io_thread)
for _name in (LOCK_FILE, BUILD_TIMES_FILE):
    warnings.filterwarnings("ignore", message=rf"Object at {re.escape(_name)} is not recognized")

# Chosen by measurement on recorded LIBERO frames (2 views, per frame; see benchmarks/bench_build.py):
# targets, float16, smooth in space (rays exactly so): blosc-zstd 3 with byte shuffle stores 2.4% of
# float16 (1.1 ms to encode), zstd 5 stores 2.2% but takes 3.6 ms. RGB compresses poorly whatever the
# codec (zstd 3: 70%, lz4: 91%); lz4 decodes in 0.08 ms against 0.46, which is what training pays.
FLOAT_CODEC = BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
IMAGE_CODEC = BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle")


@dataclass(frozen=True)
class ArraySpec:
    name: str
    dtype: str
    frame_shape: tuple[int, ...]  # shape of one row (one frame, all views)
    compressor: BloscCodec | None
    inner_chunk_frames: int | None  # None: one chunk per shard


def array_specs(num_views: int, with_rgb: bool) -> list[ArraySpec]:
    v, r = num_views, RESOLUTION
    specs = [
        # One frame, all views, per inner chunk: a training sample reads exactly one chunk.
        ArraySpec("targets", "float16", (v, len(CHANNELS), r, r), FLOAT_CODEC, 1),
        ArraySpec("K", "float32", (v, 3, 3), FLOAT_CODEC, None),
        ArraySpec("c2w", "float32", (v, 4, 4), FLOAT_CODEC, None),
        ArraySpec("valid", "bool", (v,), FLOAT_CODEC, None),
        ArraySpec("episode_index", "int64", (), FLOAT_CODEC, None),
        ArraySpec("frame_index", "int64", (), FLOAT_CODEC, None),
    ]
    if with_rgb:
        specs.append(ArraySpec("rgb", "uint8", (v, 3, r, r), IMAGE_CODEC, 1))
    return specs


def chunk_codecs(compressor: BloscCodec) -> list:
    """Every chunk: compressed, then its crc32c appended (the shard index carries one by default)."""
    return [compressor, Crc32cCodec()]


def non_finite_float16(x: np.ndarray) -> np.ndarray:
    """Where float16 `x` is inf or NaN. np.isfinite on float16 has no fast kernel; the exponent bits
    (all set: inf or NaN) say the same 10x faster. The writer refuses and verify reports the same."""
    return (x.view(np.uint16) & _FLOAT16_EXPONENT) == _FLOAT16_EXPONENT


def num_shards(num_frames: int, shard_size: int) -> int:
    return -(-num_frames // shard_size)


def shard_bounds(shard: int, num_frames: int, shard_size: int) -> tuple[int, int]:
    """Global index range [start, stop) of shard `shard`."""
    start = shard * shard_size
    return start, min(start + shard_size, num_frames)


def create_cache(
    path: Path,
    *,
    num_frames: int,
    cameras: list[str],
    shard_size: int,
    with_rgb: bool,
    attrs: dict[str, Any],
) -> None:
    """Create an empty cache at `path` (which must not exist).

    The skeleton is built beside `path` and renamed into place, so a path that exists always holds a
    complete skeleton: an interrupted creation leaves nothing a later step could take for a cache.
    """
    if path.exists():
        raise CacheError(f"{path} already exists")
    if num_frames <= 0:
        raise CacheError("cannot create a cache of zero frames")
    if shard_size < 1:
        raise CacheError(f"the shard size must be at least 1, got {shard_size}")
    staging = path.with_name(f"{path.name}{STAGING_SUFFIX}-{os.getpid()}")  # one per process: no two creations share it
    shutil.rmtree(staging, ignore_errors=True)
    try:
        _create_skeleton(staging, num_frames, cameras, shard_size, with_rgb, attrs)
        os.replace(staging, path)
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # a failed creation leaves nothing


def _create_skeleton(staging: Path, num_frames: int, cameras: list[str], shard_size: int, with_rgb: bool, attrs: dict[str, Any]) -> None:
    root = zarr.open_group(zarr.storage.LocalStore(staging), mode="w", zarr_format=3)
    for spec in array_specs(len(cameras), with_rgb):
        shape = (num_frames, *spec.frame_shape)
        shard = (shard_size, *spec.frame_shape)
        inner = shard if spec.inner_chunk_frames is None else (spec.inner_chunk_frames, *spec.frame_shape)
        root.create_array(
            spec.name,
            shape=shape,
            dtype=spec.dtype,
            chunks=inner,
            shards=shard,
            compressors=chunk_codecs(spec.compressor),
            fill_value=0,
        )
    names = [spec.name for spec in array_specs(len(cameras), with_rgb)]
    checksums = root.create_array(
        CHECKSUMS,
        shape=(num_frames, len(names)),
        dtype="uint32",
        chunks=(shard_size, len(names)),
        shards=(shard_size, len(names)),
        compressors=chunk_codecs(FLOAT_CODEC),
        fill_value=0,
    )
    checksums.attrs[COLUMNS_ATTR] = names
    # One chunk per element, so marking shard s done rewrites only its own tiny object. No checksum:
    # a mark is done only when it is exactly 1, so a damaged mark can only make a good shard rebuild.
    root.create_array(
        "shard_done",
        shape=(num_shards(num_frames, shard_size),),
        dtype="uint8",
        chunks=(1,),
        fill_value=0,
        compressors=None,
    )
    root.create_array(SEALS, shape=(num_shards(num_frames, shard_size),), dtype="uint32", chunks=(1,), fill_value=0, compressors=None)
    full_attrs = {
        "schema": SCHEMA_NAME,
        "version": SCHEMA_VERSION,
        "resolution": RESOLUTION,
        "channels": list(CHANNELS),
        "cameras": list(cameras),
        "shard_size": shard_size,
        "num_frames": num_frames,
        "gate_tau": DEFAULT_TAU,
        "has_rgb": with_rgb,
        "created_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        **attrs,
    }
    full_attrs[SEAL_KEY_ATTR] = seal_key(full_attrs)
    root.attrs[ATTRS_KEY] = full_attrs


def is_failed_skeleton(path: Path) -> bool:
    """Whether `path` is a cache skeleton that cannot be opened and has no shard done: what an
    interrupted or raced creation of older versions left in place. Nothing of value is in it."""
    try:
        attrs = json.loads((Path(path) / "zarr.json").read_text())["attributes"][ATTRS_KEY]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    if not isinstance(attrs, dict) or attrs.get("schema") != SCHEMA_NAME:
        return False
    try:
        open_cache(path, require_complete=False, check_checksums=False)
        return False
    except CacheError:
        pass
    try:
        done = zarr.open_array(zarr.storage.LocalStore(Path(path) / "shard_done"), mode="r")[:]
    except Exception:  # noqa: BLE001 -- no readable marks: none can say a shard was written
        return True
    return not bool((done == 1).any())


@dataclass
class Cache:
    """An opened, validated cache."""

    path: Path
    group: zarr.Group
    attrs: dict[str, Any]
    # Whether this handle's writer has compared the free disk space with the cache's needs
    # (cache_schemas/shard_writes.py does, once, after its first shard).
    space_checked: bool = field(default=False, compare=False)
    # Opened array handles: opening one reads its metadata from disk (0.8 ms of CPU here), and a
    # shard's write opened 16.
    _arrays: dict[str, zarr.Array] = field(default_factory=dict, repr=False, compare=False)

    @property
    def num_frames(self) -> int:
        return int(self.attrs["num_frames"])

    @property
    def cameras(self) -> list[str]:
        return list(self.attrs["cameras"])

    @property
    def shard_size(self) -> int:
        return int(self.attrs["shard_size"])

    @property
    def num_shards(self) -> int:
        return num_shards(self.num_frames, self.shard_size)

    def array(self, name: str) -> zarr.Array:
        # Store every chunk, even one equal to the fill value: no per-chunk comparison on the write
        # path, and a written shard always has its object on disk to fsync. (A runtime setting of
        # the handle, not of the stored metadata.)
        if name not in self._arrays:
            self._arrays[name] = self.group[name].with_config({"write_empty_chunks": True})  # type: ignore[union-attr]
        return self._arrays[name]

    @functools.cached_property
    def has_seals(self) -> bool:
        """Whether the cache seals its shards (checksums.py); caches made before seals do not. Asked
        on every shard write, so looked up once (the lookup reads metadata from disk)."""
        return SEALS in self.group and SEAL_KEY_ATTR in self.attrs

    def done_mask(self) -> np.ndarray:
        return self.array("shard_done")[:] == 1

    def is_complete(self) -> bool:
        return bool(self.done_mask().all())

    def shard_bounds(self, shard: int) -> tuple[int, int]:
        return shard_bounds(shard, self.num_frames, self.shard_size)

    @property
    def depth_is_metric(self) -> bool:
        return self.attrs["conventions"]["depth_kind"] == METRIC_DEPTH


def open_cache(path: Path, *, mode: str = "r", require_complete: bool = True, check_checksums: bool | None = None) -> Cache:
    """Open and validate a cache; raises CacheError naming the first problem found.

    `check_checksums` (default: when opened read-only, i.e. by every reader) checks every done
    shard of the arrays stored one chunk per shard; the big arrays are checked as they are read.
    """
    path = Path(path)
    if not path.exists():
        raise CacheError(f"no cache at {path}")
    if path.is_file():
        raise CacheError(f"{path} is a file, not a cache folder")
    try:
        group = zarr.open_group(zarr.storage.LocalStore(path, read_only=mode == "r"), mode="r" if mode == "r" else "r+", zarr_format=3)
    except Exception as exc:  # zarr raises several types for "not a group"
        raise CacheError(f"{path} is not a Zarr v3 group ({type(exc).__name__})") from None
    attrs = group.attrs.get(ATTRS_KEY)
    if not isinstance(attrs, dict) or attrs.get("schema") != SCHEMA_NAME:
        raise CacheError(f"{path} is not a g3vla cache (no '{ATTRS_KEY}' attributes)")
    if attrs.get("version") == 1:
        raise CacheError(
            f"{path} is a cache of format version 1, which has no checksums, so its bytes cannot be trusted; rebuild it with "
            f"g3vla-cache build --dataset {attrs.get('dataset', {}).get('root')} --out NEW_PATH (and its original options)"
        )
    if attrs.get("version") != SCHEMA_VERSION:
        raise CacheError(f"{path} has cache schema version {attrs.get('version')}; this tool reads version {SCHEMA_VERSION}")
    cache = Cache(path=path, group=group, attrs=attrs)
    _validate_arrays(cache)
    if check_checksums if check_checksums is not None else mode == "r":
        check_one_chunk_arrays(cache)
    if require_complete and not cache.is_complete():
        missing = int((~cache.done_mask()).sum())
        raise CacheError(f"{path} is incomplete: {missing} of {cache.num_shards} shards not done (rerun the build to finish it)")
    return cache


def _validate_arrays(cache: Cache) -> None:
    n, v = cache.num_frames, len(cache.cameras)
    expected = {spec.name: spec for spec in array_specs(v, bool(cache.attrs.get("has_rgb")))}
    present = set(cache.group.array_keys())
    for name, spec in expected.items():
        if name not in present:
            raise CacheError(f"{cache.path}: array '{name}' is missing")
        arr = cache.array(name)
        if arr.shape != (n, *spec.frame_shape):
            raise CacheError(f"{cache.path}: array '{name}' has shape {arr.shape}, expected {(n, *spec.frame_shape)}")
        if np.dtype(arr.dtype) != np.dtype(spec.dtype):
            raise CacheError(f"{cache.path}: array '{name}' has dtype {arr.dtype}, expected {spec.dtype}")
    names = list(expected)
    if (
        CHECKSUMS not in present
        or cache.array(CHECKSUMS).shape != (n, len(names))
        or cache.group[CHECKSUMS].attrs.get(COLUMNS_ATTR) != names
    ):
        raise CacheError(f"{cache.path}: the checksum table '{CHECKSUMS}' is missing or does not have one column per array")
    for name in [*names, CHECKSUMS]:
        layout_of(cache.path, name)  # raises unless stored with checksums, as format 2 is
    if "shard_done" not in present or cache.array("shard_done").shape != (cache.num_shards,):
        raise CacheError(f"{cache.path}: 'shard_done' is missing or does not have one entry per shard")


def check_fingerprint(cache: Cache, fingerprint: str, dataset_label: str, remedy: str = "use a new output path") -> None:
    """Refuse a cache built from another dataset (or from the same one since changed). The one check
    of the pipeline (resuming a build) and the trainer (reading a cache); `remedy` says what to do."""
    built_from = cache.attrs["dataset"]["fingerprint"]
    if built_from != fingerprint:
        raise CacheError(
            f"{cache.path} was built from another dataset than {dataset_label}, or from it before it changed "
            f"(fingerprint {built_from[:12]} != {fingerprint[:12]}); {remedy}"
        )
