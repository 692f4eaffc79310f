"""Gait patterns: the phase offsets of the paper's Table 1.

Each pattern gives one phase offset φ_i per leg (order RF, LF, RH, LH). The coupled network
locks to θ_i - θ_j = φ_i - φ_j: leg i runs ahead of leg j by φ_i - φ_j and so lifts off that
fraction of a cycle, (φ_i - φ_j) / 2π, earlier (ERRATA.md, eq. 1-2).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from types import MappingProxyType

import numpy as np

from gaitlab.core.legs import NUM_LEGS
from gaitlab.errors import ParameterError

__all__ = ["GAIT_PATTERNS", "GAIT_LABELS", "gait_offsets"]

_PI = math.pi

GAIT_PATTERNS = MappingProxyType(
    {
        "walk": (_PI, 0.0, 0.5 * _PI, 1.5 * _PI),
        "trot": (_PI, 0.0, 0.0, _PI),
        "pace": (_PI, 0.0, _PI, 0.0),
        "gallop": (0.0, 0.0, _PI, _PI),
    }
)
"""Table 1 phase offsets φ_i [rad], legs RF, LF, RH, LH."""

GAIT_LABELS = MappingProxyType(
    {
        "walk": "walk (lateral sequence, one foot at a time)",
        "trot": "trot (diagonal pairs)",
        "pace": "pace (lateral pairs)",
        "gallop": "gallop, a bound (front pair, then hind pair)",
        "custom": "custom phase offsets",
    }
)
"""Human labels. The paper's "gallop" moves the front legs together and the hind legs
together, which is a bound by the usual naming; the label says so."""


def gait_offsets(gait: str, custom: Sequence[float] | None = None) -> np.ndarray:
    """Phase offsets φ [rad], shape (4,), for a named gait or custom offsets.

    Raises:
        ParameterError: for an unknown name, or "custom" without four finite offsets.
    """
    if gait == "custom":
        if custom is None or len(custom) != NUM_LEGS:
            raise ParameterError("phase_offsets: gait 'custom' needs four phase offsets")
        offsets = np.asarray(custom, dtype=float)
        if not np.all(np.isfinite(offsets)):
            raise ParameterError("phase_offsets: offsets must be finite")
        return offsets
    try:
        return np.array(GAIT_PATTERNS[gait], dtype=float)
    except KeyError:
        known = ", ".join([*GAIT_PATTERNS, "custom"])
        raise ParameterError(f"gait: {gait!r} is not one of {known}") from None
