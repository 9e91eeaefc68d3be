"""mvd/envs."""
