"""Measuring a gait from phase time series: lift-off times, relative phases, duty factor.

Swing and stance run at different speeds, so instantaneous phase differences wobble within a
cycle; the clean measure of a gait pattern is the lift-off times (each leg's phase crossing 0
upwards, ERRATA.md). These functions are used by the tests, the experiments and the UI's
status read-out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gaitlab.core.legs import NUM_LEGS

__all__ = [
    "GaitMeasurement",
    "liftoff_times",
    "measure_gait",
    "relative_liftoff_phases",
    "touchdown_times",
]

_TWO_PI = 2.0 * math.pi


def liftoff_times(t: np.ndarray, phase: np.ndarray) -> list[np.ndarray]:
    """Lift-off times per leg: the phase crossing 0 from stance (< 0) to swing (>= 0).

    Args:
        t: sample times [s], shape (T,).
        phase: phases [rad] in [-π, π], shape (T, 4).

    Returns:
        Four arrays of crossing times [s], linearly interpolated between samples.
    """
    return _crossings(t, phase, wrap=False)


def touchdown_times(t: np.ndarray, phase: np.ndarray) -> list[np.ndarray]:
    """Touch-down times per leg: the phase wrapping from π (end of swing) to -π (stance)."""
    return _crossings(t, phase, wrap=True)


def _crossings(t: np.ndarray, phase: np.ndarray, *, wrap: bool) -> list[np.ndarray]:
    t = np.asarray(t, dtype=float)
    phase = np.asarray(phase, dtype=float)
    out = []
    for leg in range(phase.shape[1]):
        p0, p1 = phase[:-1, leg], phase[1:, leg]
        if wrap:
            hit = (p0 > 0) & (p1 < 0) & (p0 - p1 > math.pi)
            a, b = p0[hit] - math.pi, p1[hit] + math.pi  # distances to the wrap point
        else:
            hit = (p0 < 0) & (p1 >= 0) & (p1 - p0 < math.pi)
            a, b = p0[hit], p1[hit]
        frac = -a / (b - a)
        out.append(t[:-1][hit] + frac * (t[1:][hit] - t[:-1][hit]))
    return out


@dataclass(frozen=True)
class GaitMeasurement:
    """A gait pattern measured over the last complete cycles of a phase time series."""

    period: float
    """Mean cycle period of the reference leg [s]."""
    relative_phase: np.ndarray
    """(4,): how far each leg runs ahead of the reference leg [rad] in [0, 2π), from lift-offs:
    comparable with Table 1's φ_i - φ_ref."""
    duty_factor: np.ndarray
    """(4,): stance fraction of each leg over the measured cycles."""
    cycles: int
    """Number of complete reference cycles measured."""


def measure_gait(
    t: np.ndarray, phase: np.ndarray, *, ref_leg: int = 1, cycles: int = 2
) -> GaitMeasurement | None:
    """Measure period, relative phases and duty factors over the last ``cycles`` cycles.

    ``ref_leg`` defaults to LF, whose Table 1 offset is 0 in every gait, so ``relative_phase``
    compares directly with Table 1. Returns None if the series holds too few cycles.
    """
    t = np.asarray(t, dtype=float)
    phase = np.asarray(phase, dtype=float)
    lifts = liftoff_times(t, phase)
    ref = lifts[ref_leg]
    if len(ref) < cycles + 1:
        return None
    start, end = ref[-cycles - 1], ref[-1]
    period = (end - start) / cycles
    rel = np.zeros(NUM_LEGS)
    for leg in range(NUM_LEGS):
        # The lift-off of this leg closest before the last reference lift-off.
        earlier = lifts[leg][lifts[leg] <= end + 1e-12]
        if len(earlier) == 0:
            return None
        lead = end - earlier[-1]
        rel[leg] = (_TWO_PI * lead / period) % _TWO_PI
    window = (t >= start) & (t < end)
    duty = np.mean(phase[window] < 0.0, axis=0) if np.any(window) else np.full(NUM_LEGS, np.nan)
    return GaitMeasurement(period=period, relative_phase=rel, duty_factor=duty, cycles=cycles)


def relative_liftoff_phases(
    t: np.ndarray, phase: np.ndarray, *, ref_leg: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Per reference cycle: how far each leg's lift-off leads the reference leg's [rad].

    For every lift-off k >= 1 of ``ref_leg`` at time t_k, with period T_k = t_k - t_{k-1}, leg i
    leads by 2π (t_k - t_i) / T_k mod 2π, where t_i is leg i's last lift-off at or before t_k.

    Returns:
        ``(times, rel)``: times (K,) of the reference lift-offs and rel (K, 4) in [0, 2π).
    """
    lifts = liftoff_times(t, phase)
    ref = lifts[ref_leg]
    times, rows = [], []
    for k in range(1, len(ref)):
        period = ref[k] - ref[k - 1]
        row = np.empty(NUM_LEGS)
        for leg in range(NUM_LEGS):
            earlier = lifts[leg][lifts[leg] <= ref[k] + 1e-12]
            row[leg] = np.nan if len(earlier) == 0 else (_TWO_PI * (ref[k] - earlier[-1]) / period)
        times.append(ref[k])
        rows.append(row % _TWO_PI)
    return np.array(times), np.array(rows).reshape(-1, NUM_LEGS)
