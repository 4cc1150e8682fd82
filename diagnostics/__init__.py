"""Diagnostics of finished caches: the audit, teacher-vs-ground-truth comparison and alignment,
cross-view consistency, plots and frame sampling. They read caches through `cache_schemas` (and
`align` writes a diagnostic cache through the pipeline's shard writer)."""
