"""Stage 4: the dataset: sample schema, shard writing and reading, generation, manifest, report."""
