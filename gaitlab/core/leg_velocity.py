"""Compiled: the velocity of each foot's contact point from the measured joint and base motion.

Rigid-body kinematics of the leg chains (:mod:`gaitlab.core.leg_chains`), for a backend that
measures joint angles and rates and the base's pose and velocities (the simulation): it derives
the foot velocities the gait-quality metrics read (slip) instead of querying every link.
Compiled on demand (:func:`gaitlab.core.jit.ensure_entry`) by the backend that uses it.
"""

from __future__ import annotations

import math

import numpy as np

from gaitlab.core.jit import kernel, register_entry

__all__ = ["BASE_COLUMNS", "foot_point_velocities"]

_LEGS = 4

BASE_POSITION = 0  # 3 entries of a base state: body origin, world frame [m]
BASE_QUAT = 3  # 4 entries: orientation w x y z (world from body)
BASE_VELOCITY = 7  # 3 entries: body origin velocity, world frame [m/s]
BASE_OMEGA = 10  # 3 entries: angular velocity, world frame [rad/s]
BASE_COLUMNS = 13


@kernel()
def foot_point_velocities(
    joints, base, origins, axes, foot_offset, radius, velocity
):  # pragma: no cover - compiled
    """World velocity [m/s] of each foot's lowest point (the contact point) in ``n`` measured
    states (ticks), into velocity (n, 4, 3).

    Rigid-body kinematics of the leg chains (the convention of :mod:`gaitlab.core.leg_chains`:
    ``origins`` (4, 3, 4, 4), ``axes`` (4, 3, 3), ``foot_offset`` (4, 3) [m]) moved by the
    measured joint angles and rates, ``joints[:, 0]`` and ``joints[:, 1]`` ((n, 3, 4, 3):
    [rad], [rad/s], then a third block not read), and by the base, ``base`` (n, 13) (entries
    ``BASE_*``); one state is a batch of one, a recorded window is converted in one call. The
    point is the foot centre lowered by ``radius`` (4,) [m] along world z, a point of the last
    link: v = v_c + omega_link x (-r z), where the foot centre moves with
    v_c = v_base + omega_base x (R f) + R sum_k qd_k a_k x (f - p_k) and the last link turns at
    omega_link = omega_base + R sum_k qd_k a_k (a_k, p_k: axis and origin of joint k, f the
    foot centre, all in the body frame at the measured angles; R the body orientation).
    """
    body = np.empty((3, 3))
    rot = np.empty((3, 3))  # frame of the current joint in the body frame
    pre = np.empty((3, 3))  # the same before its rotation
    turn = np.empty((3, 3))
    point = np.empty(3)
    joint_axis = np.empty((3, 3))  # per joint, body frame
    joint_origin = np.empty((3, 3))
    foot = np.empty(3)
    for n in range(base.shape[0]):
        w = base[n, BASE_QUAT]
        x = base[n, BASE_QUAT + 1]
        y = base[n, BASE_QUAT + 2]
        z = base[n, BASE_QUAT + 3]
        body[0, 0] = 1.0 - 2.0 * (y * y + z * z)
        body[0, 1] = 2.0 * (x * y - w * z)
        body[0, 2] = 2.0 * (x * z + w * y)
        body[1, 0] = 2.0 * (x * y + w * z)
        body[1, 1] = 1.0 - 2.0 * (x * x + z * z)
        body[1, 2] = 2.0 * (y * z - w * x)
        body[2, 0] = 2.0 * (x * z - w * y)
        body[2, 1] = 2.0 * (y * z + w * x)
        body[2, 2] = 1.0 - 2.0 * (x * x + y * y)
        for leg in range(_LEGS):
            for i in range(3):
                point[i] = 0.0
                for j in range(3):
                    rot[i, j] = 1.0 if i == j else 0.0
            for k in range(3):
                for i in range(3):
                    joint_origin[k, i] = point[i] + (
                        rot[i, 0] * origins[leg, k, 0, 3]
                        + rot[i, 1] * origins[leg, k, 1, 3]
                        + rot[i, 2] * origins[leg, k, 2, 3]
                    )
                    for j in range(3):
                        pre[i, j] = (
                            rot[i, 0] * origins[leg, k, 0, j]
                            + rot[i, 1] * origins[leg, k, 1, j]
                            + rot[i, 2] * origins[leg, k, 2, j]
                        )
                ax = axes[leg, k, 0]
                ay = axes[leg, k, 1]
                az = axes[leg, k, 2]
                for i in range(3):
                    joint_axis[k, i] = pre[i, 0] * ax + pre[i, 1] * ay + pre[i, 2] * az
                    point[i] = joint_origin[k, i]
                # Rodrigues: R(a, q) = I + sin(q) K + (1 - cos(q)) K^2, K the cross-product matrix.
                s = math.sin(joints[n, 0, leg, k])
                c1 = 1.0 - math.cos(joints[n, 0, leg, k])
                turn[0, 0] = 1.0 - c1 * (ay * ay + az * az)
                turn[0, 1] = -s * az + c1 * ax * ay
                turn[0, 2] = s * ay + c1 * ax * az
                turn[1, 0] = s * az + c1 * ax * ay
                turn[1, 1] = 1.0 - c1 * (ax * ax + az * az)
                turn[1, 2] = -s * ax + c1 * ay * az
                turn[2, 0] = -s * ay + c1 * ax * az
                turn[2, 1] = s * ax + c1 * ay * az
                turn[2, 2] = 1.0 - c1 * (ax * ax + ay * ay)
                for i in range(3):
                    for j in range(3):
                        rot[i, j] = (
                            pre[i, 0] * turn[0, j] + pre[i, 1] * turn[1, j] + pre[i, 2] * turn[2, j]
                        )
            for i in range(3):
                foot[i] = point[i] + (
                    rot[i, 0] * foot_offset[leg, 0]
                    + rot[i, 1] * foot_offset[leg, 1]
                    + rot[i, 2] * foot_offset[leg, 2]
                )
            # Foot centre velocity and last link's angular velocity, body frame.
            vx = vy = vz = 0.0
            ox = oy = oz = 0.0
            for k in range(3):
                rate = joints[n, 1, leg, k]
                kx = joint_axis[k, 0] * rate
                ky = joint_axis[k, 1] * rate
                kz = joint_axis[k, 2] * rate
                dx = foot[0] - joint_origin[k, 0]
                dy = foot[1] - joint_origin[k, 1]
                dz = foot[2] - joint_origin[k, 2]
                vx += ky * dz - kz * dy
                vy += kz * dx - kx * dz
                vz += kx * dy - ky * dx
                ox += kx
                oy += ky
                oz += kz
            wx = base[n, BASE_OMEGA]
            wy = base[n, BASE_OMEGA + 1]
            wz = base[n, BASE_OMEGA + 2]
            rx = body[0, 0] * foot[0] + body[0, 1] * foot[1] + body[0, 2] * foot[2]
            ry = body[1, 0] * foot[0] + body[1, 1] * foot[1] + body[1, 2] * foot[2]
            rz = body[2, 0] * foot[0] + body[2, 1] * foot[1] + body[2, 2] * foot[2]
            # The last link's angular velocity in the world frame; the point is -r z from the
            # centre.
            lx = wx + body[0, 0] * ox + body[0, 1] * oy + body[0, 2] * oz
            ly = wy + body[1, 0] * ox + body[1, 1] * oy + body[1, 2] * oz
            r = radius[leg]
            velocity[n, leg, 0] = (
                base[n, BASE_VELOCITY]
                + (wy * rz - wz * ry)
                + (body[0, 0] * vx + body[0, 1] * vy + body[0, 2] * vz)
                - r * ly
            )
            velocity[n, leg, 1] = (
                base[n, BASE_VELOCITY + 1]
                + (wz * rx - wx * rz)
                + (body[1, 0] * vx + body[1, 1] * vy + body[1, 2] * vz)
                + r * lx
            )
            velocity[n, leg, 2] = (
                base[n, BASE_VELOCITY + 2]
                + (wx * ry - wy * rx)
                + (body[2, 0] * vx + body[2, 1] * vy + body[2, 2] * vz)
            )


def _foot_velocities_signature(nb):  # type: ignore[no-untyped-def]
    t = nb.types

    def f(ndim):  # type: ignore[no-untyped-def]
        return t.Array(t.float64, ndim, "C", readonly=True)

    return t.void(f(4), f(2), f(4), f(3), f(2), f(1), t.Array(t.float64, 3, "C"))


register_entry(foot_point_velocities, _foot_velocities_signature, on_demand=True)
