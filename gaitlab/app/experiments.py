"""``gaitlab experiment``: the paper's simulation experiments (section 3.1), one command each.

Every experiment stands the robot up (1 s, not counted), then runs a schedule of parameter sets
in the PyBullet backend at 300 Hz, as fast as the machine allows, and records the body. It
writes ``metrics.json`` (the metrics, the paper's figure where it gives one, and everything
needed to repeat the run: robot, URDF, parameters, schedule, backend settings, seed) and PNG
plots into the output directory. The simulation is deterministic: the same command gives the
same numbers.

Positions are those of the body (trunk link) origin in the world frame; the paper calls it the
CoG. Nothing here is tuned to match the paper: its robot is not the A1 (see ``report.md``).

The paper's gait is open loop, and so is every experiment by default. ``balance=True``
(``gaitlab experiment NAME --balance on``) runs the same schedules with the posture and heading
feedback of :mod:`gaitlab.core.feedback` switched on at :data:`BALANCE_GAINS`; metrics.json then
says so under "feedback" and every run's schedule lists the gains.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gaitlab import __version__
from gaitlab.app.recording import (
    CONTROL_RATE,
    PATTERN_TOLERANCE,
    STAND_UP_TIME,
    BackendFactory,
    Recording,
    pattern_settle_time,
    record,
    vertical_settle_time,
)
from gaitlab.app.report import json_default, write_report
from gaitlab.atomicfile import atomic_write_text
from gaitlab.core.feedback import commanded_yaw_rate
from gaitlab.core.params import SPEC_BY_NAME, GaitParams
from gaitlab.errors import GaitlabError
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.model import RobotModel
from gaitlab.robot.presets import PresetLibrary

__all__ = ["BALANCE_GAINS", "EXPERIMENTS", "run_experiment"]

BALANCE_GAINS: dict[str, float] = {
    "posture_gain": 0.25,
    "posture_rate_gain": 0.03,
    "posture_max_angle": SPEC_BY_NAME["posture_max_angle"].default,
    "heading_gain": 5.0,
    "heading_max_rate": SPEC_BY_NAME["heading_max_rate"].default,
}
"""Feedback gains of ``--balance on`` (SI), tuned on the A1 in PyBullet at 300 Hz (issue 10).

The rate term (0.03 s: levelling angle per rad/s of roll/pitch rate) is what keeps the bound
up: with it the bound stood 5 s in all 7 conditions tried (friction 0.6 to 1.0, two random
oscillator starts) for tilt gains 0 to 0.25, and the pace in 6 of 7. The tilt gain is small
(the Mini Pupper uses 0.8): at 0.5 (rate gain 0.025) the bound fell in 2 of the 7 and the pace
fell sooner than open loop. A larger rate gain (0.05) slowed the trot to 60-75 % of its
open-loop distance (most of the trot's pitch-rate power is at 10-20 Hz: foot impacts). Heading
5 rad/s per rad (spot_mini_mini's yaw term), at most 30 deg/s."""


def _deg(x: float) -> float:
    return round(math.degrees(x), 2)


def _r(x: float, nd: int = 4) -> float:
    return round(float(x), nd)


# ------------------------------------------------------------------------------ plotting


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise GaitlabError(
            "the experiment plots need matplotlib: pip install 'gaitlab[experiment]'"
        ) from None
    return plt


def _save(fig: Any, out: Path, name: str) -> str:
    path = out / name
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return name


# ------------------------------------------------------------------------------ experiments


@dataclass
class Context:
    """What every experiment gets."""

    model: RobotModel
    backend_factory: BackendFactory
    out: Path
    presets: PresetLibrary
    seed: int | None
    balance: dict[str, float] | None = None
    """Feedback gains laid over every schedule (``--balance on``), or None (open loop)."""
    runs: list[dict[str, Any]] = field(default_factory=list)

    def preset(self, name: str) -> GaitParams:
        return self.presets.load(name).params

    @property
    def loop(self) -> str:
        """How the gait runs, for plot titles."""
        return "open loop" if self.balance is None else "posture + heading feedback"

    def record(
        self, label: str, schedule: Sequence[tuple[float, GaitParams]], seconds: float
    ) -> Recording:
        if self.balance is not None:
            schedule = [(t, p.replace(**self.balance)) for t, p in schedule]
        rec = record(
            self.model,
            schedule,
            seconds,
            backend_factory=self.backend_factory,
            initial="pattern" if self.seed is None else "random",
            seed=self.seed,
        )
        self.runs.append(
            {
                "label": label,
                "seconds": seconds,
                "schedule": [{"t": t, "params": p.to_display()} for t, p in schedule],
                "quality": rec.quality,
            }
        )
        return rec


def exp_gaits(ctx: Context) -> dict[str, Any]:
    """5 s per gait with the Table 2 presets (paper section 3.1, first experiment)."""
    plt = _pyplot()
    seconds = 5.0
    paper = {
        "trot": {"distance_x": 1.95},
        "walk": {"distance_x": 1.0},
        "gallop": {"lateral_deviation": 0.2},
    }
    metrics: dict[str, Any] = {}
    fig, (ax_x, ax_y) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    for gait in ("walk", "trot", "pace", "gallop"):
        rec = ctx.record(gait, [(0.0, ctx.preset(gait))], seconds)
        d = rec.position - rec.position[0]
        metrics[gait] = {
            "distance_x": _r(d[-1, 0], 3),
            "lateral_deviation": _r(np.abs(d[:, 1]).max(), 3),
            "yaw_change": _deg(rec.rpy[-1, 2] - rec.rpy[0, 2]),
            "fell": rec.fell,
            "fell_at": rec.fell_at,
            "fall_reason": rec.fall_reason,
            "mean_speed": _r(d[-1, 0] / seconds, 3),
            # About the run's mean, over the whole run after the stand-up (a fall included).
            "roll_rms_deg": _deg(np.std(rec.rpy[:, 0])),
            "pitch_rms_deg": _deg(np.std(rec.rpy[:, 1])),
            "quality": rec.quality,
            "paper": paper.get(gait, {}),
        }
        label = "gallop (bound)" if gait == "gallop" else gait
        ax_x.plot(rec.t, d[:, 0], label=label)
        ax_y.plot(rec.t, d[:, 1], label=label)
    ax_x.set_ylabel("CoG x [m]")
    ax_y.set_ylabel("CoG y [m]")
    ax_y.set_xlabel("t [s]")
    ax_x.legend()
    ax_x.set_title(f"{ctx.model.name}: Table 2 gaits, {ctx.loop}")
    for a in (ax_x, ax_y):
        a.grid(alpha=0.3)
    return {"metrics": metrics, "plots": [_save(fig, ctx.out, "gaits_cog.png")]}


def _change_experiment(
    ctx: Context, name: str, before: GaitParams, after: GaitParams, what: str
) -> dict[str, Any]:
    plt = _pyplot()
    rec = ctx.record(name, [(0.0, before), (2.5, after)], 5.0)
    # Skip the first and the switch's first half second: start-up and change transients.
    metrics = {
        "mean_speed_before": _r(rec.mean_speed(0.5, 2.5), 3),
        "mean_speed_after": _r(rec.mean_speed(3.0, 5.0), 3),
        "fell": rec.fell,
        "change": what,
    }
    metrics["speed_ratio"] = (
        _r(metrics["mean_speed_after"] / metrics["mean_speed_before"], 3)
        if metrics["mean_speed_before"]
        else None
    )
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(rec.t, rec.position[:, 0] - rec.position[0, 0])
    ax.axvline(2.5, ls="--", c="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("CoG x [m]")
    ax.set_title(f"{ctx.model.name}: trot, {what} at t = 2.5 s")
    ax.grid(alpha=0.3)
    return {"metrics": metrics, "plots": [_save(fig, ctx.out, f"{name}_x.png")]}


def exp_frequency(ctx: Context) -> dict[str, Any]:
    """Trot, omega_sw 4 pi -> 6 pi at t = 2.5 s, S_L = 0.03 m (paper Fig. 9a)."""
    base = ctx.preset("trot").replace(stride_length=0.03, omega_sw=4 * math.pi)
    return _change_experiment(
        ctx, "frequency", base, base.replace(omega_sw=6 * math.pi), "omega_sw 4 pi -> 6 pi"
    )


def exp_stride(ctx: Context) -> dict[str, Any]:
    """Trot, S_L 0.03 -> 0.08 m at t = 2.5 s, omega_sw = 4 pi (paper Fig. 9b)."""
    base = ctx.preset("trot").replace(stride_length=0.03, omega_sw=4 * math.pi)
    return _change_experiment(
        ctx, "stride", base, base.replace(stride_length=0.08), "S_L 0.03 -> 0.08 m"
    )


def exp_transition(ctx: Context) -> dict[str, Any]:
    """Walk -> trot at t = 2.5 s (paper Fig. 4 and 10)."""
    plt = _pyplot()
    walk, trot = ctx.preset("walk"), ctx.preset("trot")
    rec = ctx.record("transition", [(0.0, walk), (2.5, trot)], 5.0)
    phase_time = pattern_settle_time(rec, "trot", 2.5)
    z_time = vertical_settle_time(rec, 2.5, trot.cycle_period)
    metrics = {
        "transition_time": None if phase_time is None else _r(phase_time, 3),
        "transition_time_from_cog_z": None if z_time is None else _r(z_time, 3),
        "tolerance_rad": PATTERN_TOLERANCE,
        "fell": rec.fell,
        "paper": {"transition_time": "about 1 s ('a little more than one second')"},
    }
    fig, (ax_p, ax_z) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    for leg, name in enumerate(("RF", "LF", "RH", "LH")):
        ax_p.plot(rec.t, rec.phase[:, leg], lw=0.9, label=name)
    ax_z.plot(rec.t, rec.position[:, 2])
    for a in (ax_p, ax_z):
        a.axvline(2.5, ls="--", c="k", lw=0.8)
        if phase_time is not None:
            a.axvline(2.5 + phase_time, ls=":", c="r", lw=0.8)
        a.grid(alpha=0.3)
    ax_p.set_ylabel("phase [rad]")
    ax_p.legend(ncol=4, fontsize=8)
    ax_z.set_ylabel("CoG z [m]")
    ax_z.set_xlabel("t [s]")
    ax_p.set_title(f"{ctx.model.name}: walk -> trot at t = 2.5 s")
    return {"metrics": metrics, "plots": [_save(fig, ctx.out, "transition.png")]}


TURNS = ((1, 0.5), (-1, 0.5), (1, 1.0), (-1, 1.0))
"""The four turns of the turning experiment: (direction d, radius r [m]), 3.75 s each."""


def exp_turning(ctx: Context) -> dict[str, Any]:
    """15 s, four turns alternating direction, radius 0.5 m then 1.0 m (paper Fig. 11)."""
    plt = _pyplot()
    trot = ctx.preset("trot")
    seg = 15.0 / len(TURNS)
    schedule = [
        (k * seg, trot.replace(turn_direction=d, turn_radius=r)) for k, (d, r) in enumerate(TURNS)
    ]
    rec = ctx.record("turning", schedule, 15.0)
    turns = []
    for k, (d, r) in enumerate(TURNS):
        # Measure each turn after a 0.5 s settling, over the rest of its segment.
        w = rec.window(k * seg + 0.5, (k + 1) * seg)
        yaw = rec.rpy[w, 2]
        xy = rec.position[w, :2]
        heading = float(yaw[-1] - yaw[0])
        arc = float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))
        turns.append(
            {
                "turn_direction": d,
                "commanded_radius": r,
                "heading_change_deg": _deg(heading),
                "yaw_rate_deg_s": _deg(heading / (seg - 0.5)),
                "commanded_yaw_rate_deg_s": _deg(_commanded_yaw_rate(ctx.model, schedule[k][1])),
                "achieved_radius": _r(arc / abs(heading), 3) if abs(heading) > 1e-3 else None,
                "turned_the_commanded_way": bool(np.sign(heading) == d),
            }
        )
    metrics = {
        "turns": turns,
        "fell": rec.fell,
        "segment_seconds": seg,
        "schedule": "d = +1, -1, +1, -1 at r = 0.5, 0.5, 1.0, 1.0 m",
    }
    fig, (ax_yaw, ax_xy) = plt.subplots(1, 2, figsize=(10, 4))
    ax_yaw.plot(rec.t, np.degrees(rec.rpy[:, 2]))
    for k in range(1, len(TURNS)):
        ax_yaw.axvline(k * seg, ls="--", c="k", lw=0.8)
    ax_yaw.set_xlabel("t [s]")
    ax_yaw.set_ylabel("yaw [deg]")
    ax_yaw.grid(alpha=0.3)
    ax_xy.plot(rec.position[:, 0], rec.position[:, 1])
    ax_xy.plot(rec.position[0, 0], rec.position[0, 1], "go")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ax_xy.grid(alpha=0.3)
    fig.suptitle(
        f"{ctx.model.name}: four turns (d, r) = {', '.join(f'({d:+d}, {r})' for d, r in TURNS)}"
    )
    return {"metrics": metrics, "plots": [_save(fig, ctx.out, "turning.png")]}


def exp_sidewalk(ctx: Context) -> dict[str, Any]:
    """Trot with sidewalk direction 90 deg and 45 deg, 5 s each."""
    plt = _pyplot()
    trot = ctx.preset("trot")
    metrics: dict[str, Any] = {}
    fig, ax = plt.subplots(figsize=(5.5, 5))
    for deg in (90.0, 45.0):
        rec = ctx.record(
            f"sidewalk_{deg:.0f}", [(0.0, trot.replace(direction=math.radians(deg)))], 5.0
        )
        d = rec.position[-1, :2] - rec.position[0, :2]
        # Direction of travel in the start heading's frame (the body starts facing +x).
        yaw0 = rec.rpy[0, 2]
        travel = math.atan2(d[1], d[0]) - yaw0
        metrics[f"direction_{deg:.0f}"] = {
            "commanded_direction_deg": deg,
            "travel_direction_deg": _deg(math.atan2(math.sin(travel), math.cos(travel))),
            "distance": _r(np.hypot(*d), 3),
            "heading_drift_deg": _deg(rec.rpy[-1, 2] - yaw0),
            "fell": rec.fell,
            "fall_reason": rec.fall_reason,
        }
        ax.plot(
            rec.position[:, 0] - rec.position[0, 0],
            rec.position[:, 1] - rec.position[0, 1],
            label=f"ψ = {deg:.0f}°",
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend()
    ax.grid(alpha=0.3)
    ax.set_title(f"{ctx.model.name}: sidewalk, 5 s each")
    return {"metrics": metrics, "plots": [_save(fig, ctx.out, "sidewalk.png")]}


def _commanded_yaw_rate(model: RobotModel, params: GaitParams) -> float:
    """The yaw rate [rad/s] the gait's strides ask for (what heading hold integrates)."""
    trajectory = GaitGenerator(model, params).prepared.trajectory
    return commanded_yaw_rate(
        trajectory.stride_vectors[0], trajectory.p_idle[0], math.pi / params.omega_sw
    )


HEADING_SECONDS = 20.0
"""Length of each straight run of the heading experiment [s]."""
HEADING_RUNS: tuple[tuple[str, str, dict[str, float]], ...] = (
    ("walk", "walk", {}),
    ("trot", "trot", {}),
    ("trot_fast", "trot", {"stride_length": 0.12, "omega_sw": 6 * math.pi, "body_height": 0.30}),
)
"""(label, preset, changes): the Table 2 walk and trot, and a fast trot that drifts most."""


def exp_heading(ctx: Context) -> dict[str, Any]:
    """20 s straight ahead: walk, trot, fast trot; how far the heading drifts from the start's."""
    plt = _pyplot()
    metrics: dict[str, Any] = {}
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for label, preset, changes in HEADING_RUNS:
        params = ctx.preset(preset).replace(**changes)
        rec = ctx.record(f"heading_{label}", [(0.0, params)], HEADING_SECONDS)
        # Commanded straight: the commanded heading is the heading at the start.
        error = rec.rpy[:, 2] - rec.rpy[0, 2]
        d = rec.position[:, :2] - rec.position[0, :2]
        metrics[label] = {
            "heading_error_deg": _deg(error[-1]),
            "max_abs_heading_error_deg": _deg(np.abs(error).max()),
            "distance": _r(np.hypot(*d[-1]), 3),
            "lateral_deviation": _r(np.abs(d[:, 1]).max(), 3),
            "fell": rec.fell,
            "fell_at": rec.fell_at,
            "changes": {k: SPEC_BY_NAME[k].to_display(v) for k, v in changes.items()},
        }
        ax.plot(rec.t, np.degrees(error), label=label)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("heading error [deg]")
    ax.legend()
    ax.grid(alpha=0.3)
    ax.set_title(f"{ctx.model.name}: straight ahead for {HEADING_SECONDS:.0f} s, {ctx.loop}")
    return {"metrics": metrics, "plots": [_save(fig, ctx.out, "heading.png")]}


EXPERIMENTS: dict[str, Callable[[Context], dict[str, Any]]] = {
    "gaits": exp_gaits,
    "frequency": exp_frequency,
    "stride": exp_stride,
    "transition": exp_transition,
    "turning": exp_turning,
    "sidewalk": exp_sidewalk,
    "heading": exp_heading,
}


def run_experiment(
    name: str,
    model: RobotModel,
    out: Path,
    *,
    backend_factory: BackendFactory,
    backend_info: dict[str, Any],
    seed: int | None = None,
    presets: PresetLibrary | None = None,
    balance: bool = False,
) -> dict[str, Any]:
    """Run one experiment (or "all"), write metrics.json (and report.md for "all").

    ``balance`` runs every schedule with the posture and heading feedback at
    :data:`BALANCE_GAINS` (not in the paper); metrics.json records it under "feedback".
    """
    names = list(EXPERIMENTS) if name == "all" else [name]
    if any(n not in EXPERIMENTS for n in names):
        raise GaitlabError(f"unknown experiment {name!r} (known: {', '.join(EXPERIMENTS)}, all)")
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {}
    gains = dict(BALANCE_GAINS) if balance else None
    for n in names:
        ctx = Context(model, backend_factory, out, presets or PresetLibrary(), seed, gains)
        result = EXPERIMENTS[n](ctx)
        result["runs"] = ctx.runs
        results[n] = result
    doc = {
        "gaitlab_version": __version__,
        "experiment": name,
        "robot": model.name,
        "urdf": str(model.urdf_path),
        "control_rate_hz": CONTROL_RATE,
        "stand_up_seconds": STAND_UP_TIME,
        "initial_oscillator_state": "pattern" if seed is None else "random",
        "seed": seed,
        "backend": backend_info,
        "feedback": {
            "balance": "on" if balance else "off",
            "gains": None
            if gains is None
            else {k: SPEC_BY_NAME[k].to_display(v) for k, v in gains.items()},
            "units": {k: SPEC_BY_NAME[k].shown_unit for k in BALANCE_GAINS},
            "note": "posture and heading feedback are not in the paper (open loop)",
        },
        "results": results if name == "all" else results[name],
    }
    atomic_write_text(out / "metrics.json", json.dumps(doc, indent=2, default=json_default) + "\n")
    if name == "all":
        write_report(out, doc)
    return doc
