"""What a vehicle can do: its box and rate limits (10)-(13), and the plan it flies when it has
no better one.

Inputs are normalised (SPEC 1): ``u_max = Ts * v_max`` bounds each component, ``du_max =
Ts^2 * a_max`` its change from one sample to the next.
"""

from __future__ import annotations

import numpy as np


def clip_to_limits(u: np.ndarray, u_applied: np.ndarray, u_max: np.ndarray, du_max: np.ndarray) -> np.ndarray:
    """Clip ``u`` (4,) to the box ``|u| <= u_max`` and the rate ``|u - u_applied| <= du_max``.

    The box is applied last; the two sets always intersect, since ``u_applied`` is in the box.
    """
    return np.clip(np.clip(u, u_applied - du_max, u_applied + du_max), -u_max, u_max)


def fallback_plan(
    previous_plan: np.ndarray, u_applied: np.ndarray, u_max: np.ndarray, du_max: np.ndarray
) -> np.ndarray:
    """SPEC 3's safe input: the previous plan shifted by one, each element clipped to the limits.

    Beyond the end of the previous plan the vehicle brakes to a hover (a zero input, reached
    within the rate limits): after p fallbacks in a row nothing tells where it should go.

    Parameters
    ----------
    previous_plan : (p, 4) the plan of k-1 (``u[k-1..k+p-2|k-1]``) [normalised; body frame].
    u_applied : (4,) the input applied at k-1.

    Returns
    -------
    (p, 4) the new plan; its first element is the input to apply at k.
    """
    shifted = np.vstack([previous_plan[1:], np.zeros_like(previous_plan[-1:])])
    out = np.empty_like(shifted)
    prev = u_applied
    for h in range(shifted.shape[0]):
        prev = out[h] = clip_to_limits(shifted[h], prev, u_max, du_max)
    return out
