"""Retry policy as pure functions."""

from __future__ import annotations


def compute_backoff(attempts: int, *, base_s: float = 0.5, factor: float = 2.0, max_s: float = 30.0) -> float:
    """Delay before attempt `attempts + 1`: base * factor^(attempts-1), capped."""
    if attempts <= 0:
        return 0.0
    return float(min(max_s, base_s * factor ** (attempts - 1)))
