"""Analysis of finished runs: the paper's result figures and its saliency maps.

The design in full: docs/design/mvd.analysis.md.
"""
