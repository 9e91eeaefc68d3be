"""Experiments: studies (`studies/*.toml`: a schedule advanced in time-boxed slices, its state
outside the work tree, its report in `results/`) and sweeps (the paper's grid of runs). Each run
is a `mvd-cluster up` subprocess: this package drives deploy/, deploy/ never imports it (but
for its command line, deploy/commands/tools.py)."""
