"""CasADi versions of the rotations and the formation update, for the controller.

Same conventions and equations as :mod:`ndmpc.model.kinematics`; 4-vectors are CasADi column
vectors ``[x, y, z, psi]``.
"""

from __future__ import annotations

import casadi as ca


def rotate_body_to_earth(psi: ca.SX, v: ca.SX) -> ca.SX:
    """``Tinv(psi) v`` of (5b) for a (4, 1) vector ``v``."""
    c, s = ca.cos(psi), ca.sin(psi)
    return ca.vertcat(c * v[0] - s * v[1], s * v[0] + c * v[1], v[2], v[3])


def rotate_earth_to_body(psi: ca.SX, v: ca.SX) -> ca.SX:
    """``T(psi) v = Tinv(-psi) v``."""
    return rotate_body_to_earth(-psi, v)


def formation_update(d: ca.SX, u_follower: ca.SX, u_leader: ca.SX) -> ca.SX:
    """Exact update (17)-(18): ``T(w_i) (d - u_i + Tinv(d_psi) u_j)``."""
    return rotate_earth_to_body(u_follower[3], d - u_follower + rotate_body_to_earth(d[3], u_leader))


def flown_motion(U: ca.SX, v_prev: ca.SX, drift: ca.SX, alpha) -> ca.SX:
    """:meth:`ndmpc.model.vehicle.VelocityLoop.motion` in CasADi: ``U`` (4, p) the commands
    (column h), ``v_prev`` (4,) the velocity flown over the sample before, ``drift`` (4,) [frame
    at the first step, yaw 0], ``alpha`` (4,) numbers (the loop, baked into the expressions).
    Returns (4, p) the motions, column h in the frame of step h."""
    cols, v, turned = [], v_prev, 0
    for h in range(U.shape[1]):
        v = ca.vertcat(*[v[c] + float(alpha[c]) * (U[c, h] - v[c]) if alpha[c] < 1.0 else U[c, h] for c in range(4)])
        cols.append(v + rotate_earth_to_body(turned, drift))
        turned = turned + v[3]
    return ca.horzcat(*cols)
