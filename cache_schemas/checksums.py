"""The cache's checksum table: a copy, outside the shard files, of the crc32c every chunk carries.

A chunk's own crc32c (cache_schemas/shard_file.py) proves that its bytes are intact, not that they
are this cache's bytes: a shard file copied in from another cache checks out perfectly. The array
`chunk_crc32c` (N, A) uint32 holds, for row n and array a, the crc32c of the stored chunk that holds
row n of array a (the rows of a one-chunk shard all repeat it). The writer fills a shard's rows after
the shard's data is durable and before its done mark (cache_schemas/shard_writes.py). A reader that
compares a chunk's crc with the table's pays nothing extra: the crc is the chunk's last 4 bytes.
The table is itself sharded like the data (a writer touches only its own shard) and crc32c-coded.

A shard of another cache copied in together with its table rows would still check out, so each
shard also gets a seal: `shard_seal[s]` = blake2b of the shard's table rows keyed with the cache's
`seal_key` (a hash of its attributes: what it is made from), written with the table rows. Another
cache's seal was made with another key, so a copied shard, table and seal are told apart (caches
made before seals have no `shard_seal`; verify says it cannot check that).

Every damaged chunk becomes one `DamagedCacheError` line naming the cache, the array, the shard and
the command that repairs it.
"""

from __future__ import annotations

import hashlib
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cache_schemas.errors import CacheError, DamagedCacheError
from cache_schemas.shard_file import ShardDamage, ShardLayout, decode_chunk, read_shard_chunks, stored_checksums

if TYPE_CHECKING:
    from cache_schemas.format import Cache

CHECKSUMS = "chunk_crc32c"
COLUMNS_ATTR = "columns"
SEALS = "shard_seal"
SEAL_KEY_ATTR = "seal_key"
_OPEN_THREADS = 8


def repair_command(cache_path: Path, attrs: dict[str, Any]) -> str:
    dataset = attrs.get("dataset", {}).get("root", "DATASET")
    teacher = attrs.get("teacher", {}).get("name", "TEACHER")
    return (
        f"g3vla-cache build --dataset {dataset} --teacher {teacher} --shard-size {attrs.get('shard_size')} --out {cache_path} --repair "
        "(with the original build's other options)"
    )


def damaged(cache_path: Path, attrs: dict[str, Any], array: str, shard: int, reason: str) -> DamagedCacheError:
    return DamagedCacheError(
        f"cache {cache_path}: array '{array}' shard {shard} is damaged: {reason}; repair it with: {repair_command(cache_path, attrs)}"
    )


def layout_of(cache_path: Path, name: str) -> ShardLayout:
    layout = ShardLayout.parse(Path(cache_path) / name)
    if layout is None:
        raise CacheError(
            f"{cache_path}: array '{name}' is not stored in cache format 2's layout (sharded, crc32c on every chunk and shard index)"
        )
    return layout


def columns(cache: Cache) -> list[str]:
    return list(cache.group[CHECKSUMS].attrs[COLUMNS_ATTR])


def record_checksums(cache: Cache, shard: int) -> None:
    """Fill the table's rows of `shard` from the chunks just written (read back from the files)."""
    start, stop = cache.shard_bounds(shard)
    names = columns(cache)
    rows = np.zeros((stop - start, len(names)), dtype=np.uint32)
    for a, name in enumerate(names):
        layout = layout_of(cache.path, name)
        try:
            rows[:, a] = np.repeat(stored_checksums(layout, shard), layout.chunk_rows)[: stop - start]
        except ShardDamage as exc:
            raise damaged(cache.path, cache.attrs, name, shard, f"{exc} right after it was written") from None
    cache.array(CHECKSUMS)[start:stop] = rows
    if cache.has_seals:
        cache.array(SEALS)[shard] = shard_seal(cache.attrs, shard, rows)


def seal_key(attrs: dict[str, Any]) -> str:
    """The key a cache seals its shards with: a hash of what it is made from (its attributes: the
    dataset's fingerprint, the teacher, the profile, the layout), not of when or where. Builds of the same
    data agree byte for byte; a cache of anything else has another key. (A shard of a cache of the
    same build is the same bytes, so it has nothing to catch.)"""
    identity = json.loads(json.dumps({k: v for k, v in attrs.items() if k not in ("created_at", SEAL_KEY_ATTR)}, default=str))
    dataset = identity.get("dataset", {})
    dataset.pop("root", None)  # where the dataset and its profile file lie changes no byte
    if isinstance(dataset.get("profile"), dict):
        dataset["profile"].pop("origin", None)
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:32]


def shard_seal(attrs: dict[str, Any], shard: int, table_rows: np.ndarray) -> int:
    """The seal of a shard with these table rows, as this cache's key makes it (uint32)."""
    message = np.int64(shard).tobytes() + np.ascontiguousarray(table_rows, dtype="<u4").tobytes()
    digest = hashlib.blake2b(message, key=bytes.fromhex(attrs[SEAL_KEY_ATTR]), digest_size=4).digest()
    return int.from_bytes(digest, "little")


def read_table_shard(cache_path: Path, attrs: dict[str, Any], shard: int, layout: ShardLayout) -> np.ndarray:
    """The table's rows of one shard, (rows, A), with its own checksums checked."""
    try:
        (payload,) = read_shard_chunks(layout, shard, None)
        table = decode_chunk(layout, payload)
    except ShardDamage as exc:
        raise damaged(cache_path, attrs, CHECKSUMS, shard, str(exc)) from None
    start = shard * layout.shard_rows
    return table[: min(layout.shard_rows, layout.num_rows - start)]


def expected_crcs(table_rows: np.ndarray, column: int, layout: ShardLayout) -> np.ndarray:
    """Per chunk of a shard, the crc32c the table recorded for it."""
    return table_rows[:: layout.chunk_rows, column]


def check_one_chunk_arrays(cache: Cache) -> None:
    """On open: every done shard of the arrays stored one chunk per shard (K, c2w, valid, indices:
    the ones readers load whole, through zarr) is intact and this cache's own. The big arrays are
    checked chunk by chunk as they are read (cache_schemas/rows.py). Shards are read by a few
    threads: on a network file system the reads wait on latency, not on the CPU."""
    table_layout = layout_of(cache.path, CHECKSUMS)
    names = columns(cache)
    small = [
        (a, layout) for a, layout in ((a, layout_of(cache.path, n)) for a, n in enumerate(names)) if layout.chunk_rows == layout.shard_rows
    ]

    def check(shard: int) -> None:
        table = read_table_shard(cache.path, cache.attrs, shard, table_layout)
        for a, layout in small:
            try:
                read_shard_chunks(layout, shard, expected_crcs(table, a, layout))
            except ShardDamage as exc:
                raise damaged(cache.path, cache.attrs, layout.name, shard, str(exc)) from None

    with ThreadPoolExecutor(_OPEN_THREADS, thread_name_prefix="check") as pool:
        list(pool.map(check, map(int, np.flatnonzero(cache.done_mask()))))  # re-raises the first damage
