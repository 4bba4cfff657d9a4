"""Vehicle kinematics and the formation vector model in numpy (the plant side).

Conventions (SPEC sections 1-2):

- A configuration is ``q = [x, y, z, psi]`` in the earth frame: ``[m, m, m, rad]``.
- An input is a *normalised* body-frame velocity ``u = Ts * [vx, vy, vz, wr]``: ``[m, m, m, rad]``
  per sample.
- ``Tinv(psi)`` rotates body x/y into the earth frame; z and psi pass through.
  ``T(psi) = Tinv(psi)^T = Tinv(-psi)``.

Every function accepts a leading batch axis, so the plant is vectorised over vehicles.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def wrap_angle(angle: ArrayLike) -> Array:
    """Wrap angles to (-pi, pi].

    Parameters
    ----------
    angle : array_like, any shape [rad]
    """
    a = np.asarray(angle, dtype=float)
    wrapped = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return wrapped


def rotate_body_to_earth(psi: ArrayLike, v: ArrayLike) -> Array:
    """Apply ``Tinv(psi)`` of (5b) to 4-vectors.

    Parameters
    ----------
    psi : (...,) [rad] yaw of the frame the vector is expressed in.
    v : (..., 4) vectors in that frame.

    Returns
    -------
    (..., 4) the same vectors in the rotated (earth) frame.
    """
    psi = np.asarray(psi, dtype=float)
    v = np.asarray(v, dtype=float)
    if v.shape == (4,) and psi.ndim == 0:
        # one vector (most calls an agent makes): numpy's cos and sin of the same 0-d angle and
        # the same IEEE products in plain floats, so the same bits as the array path below gives
        # it, without one numpy call per element
        c, s = float(np.cos(psi)), float(np.sin(psi))
        x, y, z, w = v.tolist()
        return np.array((c * x - s * y, s * x + c * y, z, w))
    c, s = np.cos(psi), np.sin(psi)
    out = v.copy()
    out[..., 0] = c * v[..., 0] - s * v[..., 1]
    out[..., 1] = s * v[..., 0] + c * v[..., 1]
    return out


def rotate_earth_to_body(psi: ArrayLike, v: ArrayLike) -> Array:
    """Apply ``T(psi) = Tinv(-psi)`` to 4-vectors, shapes as :func:`rotate_body_to_earth`."""
    return rotate_body_to_earth(-np.asarray(psi, dtype=float), v)


def step(q: ArrayLike, u: ArrayLike) -> Array:
    """One sample of the kinematics (14): ``q[k+1] = q[k] + Tinv(psi[k]) u[k]``.

    Parameters
    ----------
    q : (..., 4) [m, m, m, rad; earth frame] configurations at k.
    u : (..., 4) [m, m, m, rad; body frame] normalised inputs applied over sample k.

    Returns
    -------
    (..., 4) configurations at k+1. Yaw is not wrapped: the plant keeps the continuous angle.
    """
    q = np.asarray(q, dtype=float)
    return q + rotate_body_to_earth(q[..., 3], u)


def rollout(q0: ArrayLike, inputs: ArrayLike) -> Array:
    """Integrate (14) over a sequence of inputs.

    Parameters
    ----------
    q0 : (4,) start configuration [earth frame].
    inputs : (n, 4) normalised inputs [body frame].

    Returns
    -------
    (n + 1, 4) configurations, ``q0`` first.
    """
    return rollout_many(np.asarray(q0, dtype=float)[None], np.asarray(inputs, dtype=float)[None])[0]


def rollout_many(q0: ArrayLike, inputs: ArrayLike) -> Array:
    """Integrate (14) over each of several vehicles' inputs at once (:func:`rollout` is one).

    The yaw at each step is the running sum of the yaw inputs, and each coordinate the running
    sum of its rotated inputs (numpy's ``cumsum``, which adds in order, as the loop of
    :func:`step` does), so the work is a few array calls whatever the horizon; the products are
    the ones :func:`step` computes, in its order.

    Parameters
    ----------
    q0 : (n, 4) start configurations [earth frame].
    inputs : (n, p, 4) normalised inputs of each [its body frame].

    Returns
    -------
    (n, p + 1, 4) configurations, ``q0`` first.
    """
    q0 = np.asarray(q0, dtype=float)
    u = np.asarray(inputs, dtype=float)
    path = np.empty((u.shape[0], u.shape[1] + 1, 4))
    path[:, 0] = q0
    path[:, 1:] = u  # z and yaw move by their inputs; x and y by the rotated ones, below
    psi = np.cumsum(path[:, :-1, 3], axis=1)  # the yaw at 0..p-1
    c, s = np.cos(psi), np.sin(psi)
    path[:, 1:, 0] = c * u[..., 0] - s * u[..., 1]
    path[:, 1:, 1] = s * u[..., 0] + c * u[..., 1]
    return np.cumsum(path, axis=1)


def displacement(q_leader: ArrayLike, q_follower: ArrayLike) -> Array:
    """Displacement (16) of the leader j seen from follower i, in i's body frame.

    ``d_ji = T(psi_i) (q_j - q_i)``.

    Parameters
    ----------
    q_leader : (..., 4) [earth frame]
    q_follower : (..., 4) [earth frame]

    Returns
    -------
    (..., 4) [m, m, m, rad; follower's frame]. The yaw component is the raw difference
    ``psi_j - psi_i`` (not wrapped), so that the exact update (17) holds to round-off.
    """
    q_leader = np.asarray(q_leader, dtype=float)
    q_follower = np.asarray(q_follower, dtype=float)
    return rotate_earth_to_body(q_follower[..., 3], q_leader - q_follower)


def formation_update(d: ArrayLike, u_follower: ArrayLike, u_leader: ArrayLike) -> Array:
    """Exact one-step update (17)-(18) of the displacement.

    ``d[k+1] = T(w_i) (d[k] - u_i[k] + Tinv(d_psi[k]) u_j[k])``, with ``w_i = u_i[3]``.

    Parameters
    ----------
    d : (..., 4) displacement at k [follower frame].
    u_follower : (..., 4) follower's normalised input at k [its body frame].
    u_leader : (..., 4) leader's normalised input at k [its body frame].

    Returns
    -------
    (..., 4) displacement at k+1 [follower frame at k+1].
    """
    d = np.asarray(d, dtype=float)
    u_follower = np.asarray(u_follower, dtype=float)
    u_leader = np.asarray(u_leader, dtype=float)
    if d.shape == u_follower.shape == u_leader.shape == (4,):
        # one displacement (the warm start's recurrence): the two rotations' plain-float path
        # (rotate_body_to_earth) without the arrays between them; the same operations in order
        dx, dy, dz, dw = d.tolist()
        fx, fy, fz, fw = u_follower.tolist()
        lx, ly, lz, lw = u_leader.tolist()
        c, s = float(np.cos(d[3])), float(np.sin(d[3]))
        ix, iy = (dx - fx) + (c * lx - s * ly), (dy - fy) + (s * lx + c * ly)
        back = -u_follower[3]
        c, s = float(np.cos(back)), float(np.sin(back))
        return np.array((c * ix - s * iy, s * ix + c * iy, (dz - fz) + lz, (dw - fw) + lw))
    inner = d - u_follower + rotate_body_to_earth(d[..., 3], u_leader)
    return rotate_earth_to_body(u_follower[..., 3], inner)


def horizontal_separations(q: ArrayLike) -> Array:
    """Pairwise horizontal distances.

    Parameters
    ----------
    q : (n, 4) configurations [earth frame].

    Returns
    -------
    (n, n) [m]; the diagonal is +inf so that ``min`` gives the closest pair.
    """
    xy = np.asarray(q, dtype=float)[:, :2]
    diff = xy[:, None, :] - xy[None, :, :]
    dist = np.sqrt(np.sum(diff**2, axis=-1))
    np.fill_diagonal(dist, np.inf)
    return dist
