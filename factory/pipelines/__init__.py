"""Pipelines: a run's stages as jobs for the coordinator (generate, label, self-learn), the Protocol they satisfy, and the registry that rebuilds one from a run folder."""
