"""`g3vla-cache build --repair`: before the build resumes, the shards `verify` finds damaged lose
their done marks and their files (cache_schemas/shard_writes.py), so the resume rebuilds exactly
those; a build is deterministic, so the repaired cache has the bytes of the original build."""

from __future__ import annotations

from cache_schemas.format import Cache
from cache_schemas.shard_writes import clear_shards
from diagnostics.verify import damaged_shards, verify_cache


def clear_damaged_shards(cache: Cache, progress: bool = True) -> list[int]:
    """Verify the cache; un-mark and delete its damaged shards; return their numbers."""
    damaged = damaged_shards(verify_cache(cache.path, progress=progress))
    clear_shards(cache, damaged)
    return damaged
