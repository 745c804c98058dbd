"""Experiments and tools over runs: the paper's Table I and Table III, export, importers of real data, preview."""
