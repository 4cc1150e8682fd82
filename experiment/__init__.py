"""`g3vla-experiment`: a spec (experiments/*.json) -> recording, caches, one training run per
(variant, seed), evaluations, and the ablation's results table and figure. The top floor of the
project: it uses every other package's public functions, and nothing imports it."""
