"""Learning: data splits over dataset shards, the one training loop, metrics and evaluation.

It imports models (the registry), never the reverse."""
