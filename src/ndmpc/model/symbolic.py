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
