"""What ``gaitlab experiment`` reports: ``report.md`` of ``experiment all`` (our measurements
beside the paper's figures) and the few lines printed in the terminal."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from gaitlab.atomicfile import atomic_write_text

__all__ = ["json_default", "summarize", "write_report"]

_WHY_DIFFERENT = """\
**Why the numbers differ from the paper.** The paper's robot (Voltbro / MSU) is not available;
this is the {robot} in PyBullet with its URDF inertias, position-controlled joints within the
URDF effort limits, and open loop (no balance feedback), as in the paper. Nothing was tuned to
match the paper. In stance a foot sweeps S_L backwards in the stance time T_stance = π/ω_sw, so a
robot whose feet do not slip advances at most S_L / T_stance: with the Table 2 trot
(S_L = 0.06 m, T_stance = 0.25 s) that is 0.24 m/s, 1.2 m in 5 s. The paper's 1.95 m is beyond
that no-slip limit with this reading of eq. 4 (ERRATA.md), so a faithful implementation cannot
reach it on this robot. gaitlab also grows the stride from zero over the first 0.5 s of each run
(starting at full stride would move the feet up to S_L/2 in one tick and kick the robot), which
costs about 0.06 m of the trot's 5 s distance. Pace (lateral pairs) and the bound ("gallop")
leave the body supported on one side or one end for part of each cycle; without feedback the A1
rolls or pitches over, which matches the paper calling its gallop the least stable gait and
asking for stabilisation. Falls are detected (tilt over 60 degrees, body origin below 40 % of the
body height, or a link other than a foot on the ground) and the gait stops there."""


def _fmt(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


_QUALITY_COLUMNS = (
    ("speed [m/s]", lambda q: q["speed"][0]),
    ("commanded [m/s]", lambda q: q["commanded_speed"][0]),
    ("speed ratio", lambda q: q["speed_ratio"]),
    ("yaw rate [deg/s]", lambda q: math.degrees(q["yaw_rate"])),
    ("roll RMS [deg]", lambda q: math.degrees(q["roll_rms"])),
    ("pitch RMS [deg]", lambda q: math.degrees(q["pitch_rms"])),
    ("height RMS [mm]", lambda q: 1000.0 * q["height_rms"]),
    ("foot slip [m/s]", lambda q: q["foot_slip"]),
    ("cost of transport", lambda q: q["cost_of_transport"]),
    ("duty factor", lambda q: None if q["duty_factor"] is None else sum(q["duty_factor"]) / 4),
    ("phase error [rad]", lambda q: q["phase_error"]),
)


def _cell(getter: Any, quality: dict[str, Any]) -> str:
    try:
        return _fmt(getter(quality))
    except (KeyError, TypeError):  # a value not measured
        return "–"


def _quality_table(caption: str, rows: list[tuple[str, dict[str, Any] | None]]) -> list[str]:
    """A markdown table of :class:`~gaitlab.core.metrics.GaitMetrics` dicts, one row each."""
    lines = [
        f"{caption}; – = not measured, or the run fell before the metrics had 0.5 s.",
        "",
        "| run | " + " | ".join(name for name, _ in _QUALITY_COLUMNS) + " | fell |",
        "|---|" + "---|" * (len(_QUALITY_COLUMNS) + 1),
    ]
    for label, quality in rows:
        if quality is None:
            cells = ["–"] * (len(_QUALITY_COLUMNS) + 1)
        else:
            cells = [_cell(get, quality) for _, get in _QUALITY_COLUMNS]
            cells.append(_fmt(quality.get("fell")))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def write_report(out: Path, doc: dict[str, Any]) -> Path:
    """Write ``out/report.md`` from the ``metrics.json`` document of an "all" run."""
    r = doc["results"]
    lines = [
        f"# gaitlab experiments: {doc['robot']}",
        "",
        f"gaitlab {doc['gaitlab_version']}, {doc['control_rate_hz']:.0f} Hz control and physics, "
        f"backend `{doc['backend'].get('name')}` ({', '.join(f'{k}={v}' for k, v in doc['backend'].items() if k != 'name')}), "
        f"oscillators start {doc['initial_oscillator_state']}"
        + (f" (seed {doc['seed']})" if doc["seed"] is not None else "")
        + f", {doc['stand_up_seconds']:.0f} s stand-up before each run. URDF: `{doc['urdf']}`.",
        "All positions are the body origin (the paper's CoG) in the world frame.",
        "",
        "## 1. Gaits, 5 s each, Table 2 parameters",
        "",
        "| gait | distance x [m] | paper | max abs y [m] | paper | yaw change [deg] | mean speed [m/s] | fell |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for gait, m in r["gaits"]["metrics"].items():
        paper = m.get("paper", {})
        label = "gallop (a bound)" if gait == "gallop" else gait
        fell = _fmt(m["fell"]) + (
            f" at {m['fell_at']:.2f} s ({m['fall_reason']})" if m["fell"] else ""
        )
        lines.append(
            f"| {label} | {_fmt(m['distance_x'])} | {_fmt(paper.get('distance_x'))} | "
            f"{_fmt(m['lateral_deviation'])} | {_fmt(paper.get('lateral_deviation'))} | "
            f"{_fmt(m['yaw_change'])} | {_fmt(m['mean_speed'])} | {fell} |"
        )
    lines += ["", "![gaits](gaits_cog.png)", ""]
    lines += _quality_table(
        "Gait quality of each gait (gaitlab's metrics over the run at full stride)",
        [
            ("gallop (a bound)" if g == "gallop" else g, m.get("quality"))
            for g, m in r["gaits"]["metrics"].items()
        ],
    )
    lines += ["## 2. Changing stride frequency and stride length at t = 2.5 s (Fig. 9)", ""]
    lines += [
        "| experiment | change | mean speed before [m/s] | after [m/s] | ratio | fell |",
        "|---|---|---|---|---|---|",
    ]
    for exp in ("frequency", "stride"):
        m = r[exp]["metrics"]
        lines.append(
            f"| {exp} | {m['change']} | {_fmt(m['mean_speed_before'])} | {_fmt(m['mean_speed_after'])} | "
            f"{_fmt(m['speed_ratio'])} | {_fmt(m['fell'])} |"
        )
    lines += [
        "",
        "The paper shows that both changes speed the robot up (Fig. 9) without giving numbers. "
        "The no-slip expectation is a ratio of 1.5 for the frequency change (4π → 6π) and 2.67 "
        "for the stride change (0.03 → 0.08 m).",
        "",
        "![frequency](frequency_x.png)",
        "",
        "![stride](stride_x.png)",
        "",
    ]
    m = r["transition"]["metrics"]
    lines += [
        "## 3. Walk to trot at t = 2.5 s (Fig. 4, 10)",
        "",
        "| measure | ours [s] | paper |",
        "|---|---|---|",
        f"| oscillator phases within {m['tolerance_rad']} rad of trot (lift-off times) | {_fmt(m['transition_time'])} | a little over 1 s |",
        f"| body vertical oscillation settles (90 % of the way from its walk to its trot level) | {_fmt(m['transition_time_from_cog_z'])} | about 1 s (Fig. 10) |",
        "",
        "![transition](transition.png)",
        "",
    ]
    m = r["turning"]["metrics"]
    lines += [
        "## 4. Turning, 15 s, four turns (Fig. 11)",
        "",
        f"Schedule: {m['schedule']}, {m['segment_seconds']:.2f} s each, measured after 0.5 s of each.",
        "",
        "| d | commanded r [m] | heading change [deg] | yaw rate [deg/s] | achieved radius [m] | right way |",
        "|---|---|---|---|---|---|",
    ]
    for t in m["turns"]:
        lines.append(
            f"| {t['turn_direction']:+d} | {t['commanded_radius']} | {_fmt(t['heading_change_deg'])} | "
            f"{_fmt(t['yaw_rate_deg_s'])} | {_fmt(t['achieved_radius'])} | {_fmt(t['turned_the_commanded_way'])} |"
        )
    lines += [
        "",
        "The paper shows the four turns without numbers. The achieved radius is the path length "
        "divided by the heading change, measured over each segment right after the previous turn "
        "(the trot's sway adds a little path length; the change of direction leaves a transient). "
        "gaitlab turns the body as one rigid rotation about the commanded centre: each leg's "
        "stride is tangent to its own circle about the centre and scaled by its distance to it "
        "(eq. 14 gives the directions, the lengths are not in the paper; with one stride length "
        "for every leg the A1 turned on circles 14 % and 25 % too wide at r = 0.5 and 1 m). "
        "S_L is the stride of the body centre, so the body moves at the straight-line speed.",
        "",
        "![turning](turning.png)",
        "",
    ]
    lines += [
        "## 5. Sidewalk, 5 s each",
        "",
        "| commanded ψ [deg] | travel direction [deg] | distance [m] | heading drift [deg] | fell |",
        "|---|---|---|---|---|",
    ]
    for m in r["sidewalk"]["metrics"].values():
        fell = _fmt(m["fell"]) + (f" ({m['fall_reason']})" if m["fell"] else "")
        lines.append(
            f"| {m['commanded_direction_deg']:.0f} | {_fmt(m['travel_direction_deg'])} | {_fmt(m['distance'])} | "
            f"{_fmt(m['heading_drift_deg'])} | {fell} |"
        )
    lines += ["", "![sidewalk](sidewalk.png)", ""]
    every = [
        (f"{exp}: {run['label']}", run.get("quality"))
        for exp, result in r.items()
        if exp != "gaits"
        for run in result.get("runs", [])
    ]
    lines += ["## 6. Gait quality of every run", ""]
    lines += _quality_table("The schedule's last parameter set, over its run at full stride", every)
    lines += [_WHY_DIFFERENT.format(robot=doc["robot"]), ""]
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def json_default(obj: Any) -> Any:
    """``json.dumps``' ``default`` for metrics: numpy scalars and dataclasses."""
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def summarize(name: str, doc: dict[str, Any]) -> str:
    """A few lines for the terminal about ``doc``, the metrics.json of experiment ``name``."""
    results = doc["results"] if name == "all" else {name: doc["results"]}
    lines = [
        f"{doc['robot']}, {doc['control_rate_hz']:.0f} Hz, backend {doc['backend'].get('name')}, "
        f"feedback {doc['feedback']['balance']}"
    ]
    for exp, result in results.items():
        lines.append(
            f"{exp}: {json.dumps(_without_quality(result['metrics']), default=json_default)}"
        )
    lines.append("gait-quality metrics of every run: metrics.json ('quality')")
    return "\n".join(lines)


def _without_quality(metrics: Any) -> Any:
    """The metrics less the bulky per-run 'quality' dicts (they are in metrics.json)."""
    if isinstance(metrics, dict):
        return {k: _without_quality(v) for k, v in metrics.items() if k != "quality"}
    if isinstance(metrics, list):
        return [_without_quality(v) for v in metrics]
    return metrics
