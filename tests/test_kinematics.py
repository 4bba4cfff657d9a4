"""The model against analytic truth: (14), (16) and the exact update (17)-(18)."""

from __future__ import annotations

import numpy as np
import pytest

from ndmpc.model import (
    displacement,
    formation_update,
    rollout,
    rollout_many,
    rotate_body_to_earth,
    rotate_earth_to_body,
    step,
    wrap_angle,
)


def test_rotation_is_orthogonal_and_inverse() -> None:
    rng = np.random.default_rng(0)
    psi = rng.uniform(-10, 10, 50)
    v = rng.normal(size=(50, 4))
    back = rotate_earth_to_body(psi, rotate_body_to_earth(psi, v))
    np.testing.assert_allclose(back, v, atol=1e-12)
    np.testing.assert_allclose(
        np.linalg.norm(rotate_body_to_earth(psi, v)[:, :2], axis=1), np.linalg.norm(v[:, :2], axis=1), atol=1e-12
    )
    # z and psi pass through
    np.testing.assert_array_equal(rotate_body_to_earth(psi, v)[:, 2:], v[:, 2:])


def array_rotation(psi, v) -> np.ndarray:
    """``rotate_body_to_earth`` as numpy arrays compute it, element by element (its array path)."""
    psi, v = np.asarray(psi, dtype=float), np.asarray(v, dtype=float)
    c, s = np.cos(psi), np.sin(psi)
    out = v.copy()
    out[..., 0] = c * v[..., 0] - s * v[..., 1]
    out[..., 1] = s * v[..., 0] + c * v[..., 1]
    return out


def test_one_vector_rotates_as_the_array_path_does_to_the_bit() -> None:
    """A single (4,) vector takes the plain-float path; its result is the array path's for the
    same angle, bit for bit, whatever the angle's and the vector's scale and type."""
    rng = np.random.default_rng(7)
    psi = rng.uniform(-20, 20, 2000) * 10.0 ** rng.uniform(-9, 0, 2000)
    v = rng.normal(size=(2000, 4)) * 10.0 ** rng.uniform(-6, 4, (2000, 1))
    for i in range(len(psi)):
        np.testing.assert_array_equal(rotate_body_to_earth(psi[i], v[i]), array_rotation(psi[i], v[i]))
        np.testing.assert_array_equal(rotate_earth_to_body(float(psi[i]), list(v[i])), array_rotation(-psi[i], v[i]))
    one = rotate_body_to_earth(np.array(np.pi / 2), np.array([1.0, 0.0, 3.0, 4.0], dtype=np.float32))
    assert one.dtype == np.float64 and one.shape == (4,)
    np.testing.assert_allclose(one, [0.0, 1.0, 3.0, 4.0], atol=1e-15)


def test_one_displacement_updates_as_the_array_path_does_to_the_bit() -> None:
    """``formation_update`` of single (4,) vectors takes the plain-float path; its result is the
    array path's for the same angles (numpy's cos and sin of the same 0-d values), bit for bit,
    and the batch's to round-off."""
    rng = np.random.default_rng(5)
    d = rng.normal(size=(2000, 4)) * 10.0 ** rng.uniform(-3, 3, (2000, 1))
    d[:, 3] = rng.uniform(-20, 20, 2000)
    uf, ul = rng.normal(size=(2000, 4)), rng.normal(size=(2000, 4))
    batch = formation_update(d, uf, ul)
    for i in range(len(d)):
        one = formation_update(d[i], uf[i], ul[i])
        inner = d[i] - uf[i] + array_rotation(d[i][3], ul[i])
        np.testing.assert_array_equal(one, array_rotation(-uf[i][3], inner))
        np.testing.assert_allclose(one, batch[i], rtol=1e-13, atol=1e-12)
    assert formation_update(list(d[0]), tuple(uf[0]), ul[0]).dtype == np.float64


def test_step_moves_forward_along_heading() -> None:
    q = np.array([1.0, 2.0, 3.0, np.pi / 2])
    # forward 1 m in the body frame at heading 90 deg is +y in the earth frame
    np.testing.assert_allclose(step(q, [1.0, 0.0, 0.5, 0.1]), [1.0, 3.0, 3.5, np.pi / 2 + 0.1], atol=1e-15)


def test_rollout_many_is_each_vehicles_step_loop() -> None:
    """The running sums (``rollout`` is one vehicle's) compute what p calls of ``step``
    compute: the same products, added in the same order (to round-off: numpy's cos of a 2-D
    array and of its columns one by one agree to the bit on the machine this was written on,
    which no one promises elsewhere)."""
    rng = np.random.default_rng(11)
    for n, p in ((1, 1), (3, 4), (8, 3), (5, 12)):
        q0 = rng.normal(size=(n, 4)) * 50.0
        q0[:, 3] = rng.uniform(-20, 20, n)
        u = rng.normal(size=(n, p, 4))
        loop = np.empty((n, p + 1, 4))  # (14) a step at a time
        loop[:, 0] = q0
        for h in range(p):
            loop[:, h + 1] = step(loop[:, h], u[:, h])
        got = rollout_many(q0, u)
        np.testing.assert_array_equal(rollout(q0[0], u[0]), got[0])  # one vehicle's, the same
        assert got.shape == (n, p + 1, 4)
        np.testing.assert_allclose(got, loop, rtol=0, atol=1e-12)
    # analytic: 1 m forward a sample at a fixed heading of 30 deg, climbing 0.5 m a sample
    psi = np.pi / 6
    line = rollout_many([[2.0, -1.0, 4.0, psi]], np.tile([1.0, 0.0, 0.5, 0.0], (1, 6, 1)))[0]
    h = np.arange(7)
    np.testing.assert_allclose(line[:, 0], 2.0 + h * np.cos(psi), atol=1e-12)
    np.testing.assert_allclose(line[:, 1], -1.0 + h * np.sin(psi), atol=1e-12)
    np.testing.assert_allclose(line[:, 2:], np.stack([4.0 + 0.5 * h, np.full(7, psi)], axis=1), atol=1e-12)
    assert rollout_many(np.zeros((2, 4)), np.zeros((2, 0, 4))).shape == (2, 1, 4)


def test_exact_update_equals_recomputed_displacement() -> None:
    """(17)-(18) is exact: iterating it equals (16) recomputed from integrated configurations."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        qi = rng.normal(scale=20, size=4)
        qj = rng.normal(scale=20, size=4)
        ui = rng.normal(scale=[2, 2, 2, 0.3], size=(100, 4))
        uj = rng.normal(scale=[2, 2, 2, 0.3], size=(100, 4))
        traj_i, traj_j = rollout(qi, ui), rollout(qj, uj)
        d = displacement(qj, qi)
        for k in range(100):
            d = formation_update(d, ui[k], uj[k])
            truth = displacement(traj_j[k + 1], traj_i[k + 1])
            np.testing.assert_allclose(d, truth, rtol=0, atol=1e-9)


def test_displacement_in_follower_frame() -> None:
    # follower at origin heading +y; leader 5 m north (+y) is 5 m ahead in the follower frame
    d = displacement([0.0, 5.0, 1.0, 1.0], [0.0, 0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(d, [5.0, 0.0, 1.0, 1.0 - np.pi / 2], atol=1e-12)


@pytest.mark.parametrize(
    "angle, wrapped", [(np.pi, np.pi), (-np.pi, np.pi), (3 * np.pi, np.pi), (0.5, 0.5), (-7.0, -7.0 + 2 * np.pi)]
)
def test_wrap_angle(angle: float, wrapped: float) -> None:
    assert wrap_angle(angle) == pytest.approx(wrapped)
