"""The `mvd-cluster` commands, by theme; `deploy/cli.py` registers them."""
