"""The block layout of the compiled kernels: :data:`BLOCK_ROBOTS` robots as one flat array.

The kernels of :mod:`gaitlab.core.kernels` work on blocks of robots in structure-of-arrays
form: one row per quantity (a state component, a coefficient, a foot coordinate of one leg),
one column per robot, and every loop over the block's robots innermost, so that the compiler
vectorises it (four robots per instruction with AVX2).

Why one flat array with rows at constant offsets: a loop that writes some rows and reads others
vectorises only if the compiler can prove that they do not overlap. Rows of one flat array at
offsets that are constant multiples of :data:`BLOCK_ROBOTS` give it that proof; rows of a 2-D
array, or of separate arrays, have strides known only at run time, and LLVM then needs a
run-time overlap test per pair of rows, gives up ("too many memory checks") and runs the loop
one robot at a time (measured: the CPG derivative took 90 ns per robot that way, 27 ns here).

The layout, in rows (element offset = row * BLOCK_ROBOTS + robot):

* rows shared by the legs: :data:`HEIGHT` (stride height S_H), :data:`AMPLITUDE` (the stride
  amplitude) and :data:`LEVEL` (3 rows, the posture correction's z row);
* four leg blocks of :data:`LEG_ROWS` rows from :data:`LEGS_AT` (:func:`leg_row`): the leg's
  stride vector, neutral foot and stride correction (from the mapping and correction tables),
  its phase, foot target, joint angles, IK residual and within-limits flag (1.0 or 0.0);
* the CPG's rows from :data:`CPG_AT` (:mod:`gaitlab.core.cpg_kernels`: coefficients, state and
  the RK4 stages).

Within a leg block the fields are at the same offsets for every leg. A loop over legs outside
the loop over robots takes the leg's block as a view (:func:`leg_block`) and indexes it with
constants plus the robot: an offset computed from the leg inside the index defeats the proof
(numba's negative-index wrap-around becomes a select LLVM cannot see through).
"""

from __future__ import annotations

from gaitlab.core.jit import kernel

__all__ = [
    "AMPLITUDE",
    "BLOCK_ROBOTS",
    "CPG_AT",
    "HEIGHT",
    "LEGS_AT",
    "LEG_DELTA",
    "LEG_FOOT",
    "LEG_IDLE",
    "LEG_PHASE",
    "LEG_Q",
    "LEG_RESIDUAL",
    "LEG_ROWS",
    "LEG_STRIDE",
    "LEG_WITHIN",
    "LEVEL",
    "leg_block",
    "leg_row",
]

BLOCK_ROBOTS = 64
"""Robots per block, the unit of the parallel loop too (a block is 66 kB)."""

HEIGHT = 0  # S_H [m]
AMPLITUDE = 1  # stride amplitude in [0, 1]
LEVEL = 2  # 3 rows: the z row of Ry(c_pitch) Rx(c_roll)
LEGS_AT = 5

# The fields of a leg block (rows from leg_row(leg, 0)).
LEG_STRIDE = 0  # 3 rows: stride vector S_i [m]
LEG_IDLE = 3  # 3 rows: neutral foot P_idle [m]
LEG_DELTA = 6  # 3 rows: the feedback's stride vector change [m]
LEG_PHASE = 9  # phase [rad]
LEG_FOOT = 10  # 3 rows: foot target [m]
LEG_Q = 13  # 3 rows: joint angles [rad]
LEG_RESIDUAL = 16  # distance of the solved foot from the target [m]
LEG_WITHIN = 17  # 1.0 when the angles are within the joint limits, else 0.0
LEG_ROWS = 18

CPG_AT = LEGS_AT + 4 * LEG_ROWS
"""First row of the CPG's part (its rows: :data:`gaitlab.core.cpg_kernels.BLOCK_ROWS`)."""


@kernel(inline=True)
def leg_row(leg, field):  # pragma: no cover - compiled
    """The element offset of row ``field`` of ``leg``'s block."""
    return (LEGS_AT + leg * LEG_ROWS + field) * BLOCK_ROBOTS


@kernel(inline=True)
def leg_block(w, leg):  # pragma: no cover - compiled
    """``leg``'s block of ``w`` as a view: its field f of robot b is ``[f * BLOCK_ROBOTS + b]``."""
    start = leg_row(leg, 0)
    return w[start : start + LEG_ROWS * BLOCK_ROBOTS]
