"""The local problem (25) of one agent, built once as a parametric NLP, in two formulations.

**paper** (SPEC 3). Decision vector ``x = [U (p x 4, row-major), a (4), s (4)]``: ``U[h] =
u[k+h|k]`` the plan in normalised units [body frame], ``a`` the auxiliary vector, ``s`` the
diagonal of ``S``. Parameters, packed by :meth:`~ndmpc.control.layout.ProblemLayout.pack` (the follower's frame at k):

===============  =========  =====================================================================
name             shape      meaning
===============  =========  =====================================================================
d0               (4,)       displacement to the leader at k, ``d_ji[k]`` (16), predicted
d_des            (4,)       desired displacement ``d~``
u_leader         (p, 4)     the leader's inputs ``u_j[k..k+p-1]`` (from its delayed plan)
u_applied        (4,)       the input applied at k-1, ``u[k-1|k]``
u_prev_plan      (p-1, 4)   this agent's previous plan ``u[k..k+p-2|k-1]``
others_d         (n, 4)     ``d_li[k]`` of every other vehicle l (16)
others_active    (n,)       1 where vehicle l is known, 0 to drop its constraint
others_u         (n, p, 4)  l's inputs over the horizon (only with ``collision: horizon``)
===============  =========  =====================================================================

Constraints ``g`` in order: rate (p x 4, linear), contraction (p), collision (n or n x p).

**robust** (SPEC 7). ``x = [U, a, s, t (p)]`` and, for the recovery stage, ``sigma (p)`` after
them (``2 p + 1`` with obstacles: the vehicles' rows' slacks, the obstacles', then the obstacles'
look-ahead's); ``t_h >= 0``
relaxes the contraction row h by an exact penalty (``W_CONTRACTION t_h`` in the cost, zero
whenever (25d) can be met), ``sigma_h >= 0`` every collision row of step h (``W_SEPARATION
sigma_h``, an obstacle's a hundred times that: the recovery stage restores separation as fast as
the limits allow, and gives up a vehicle's before an obstacle's).
The parameters replace ``others_d``/``others_u`` by the others' predicted path and margins:

===============  ============  ==================================================================
root_d0          (4,)          displacement to V0 at k, predicted (the formation's root)
root_des         (4,)          its desired value: the offsets composed up the leader tree
u_root           (p, 4)        V0's inputs over the horizon
root_on          (1,)          1 when the vehicle followed is not V0 itself, else 0
others_pos       (n, p+1, 2)   l's predicted horizontal position at k..k+p [m; i's frame at k]
others_r         (n, p)        the collision radius against l over step h: ``d_safe +
                               horizon_margin_m`` plus the uncertainty of l's position [m]
others_active    (n,)          1 for a vehicle of the collision set, 0 for an empty slot
v_prev           (4,)          flown (SPEC 11): the velocity flown over k-1 [normalised; body frame]
drift            (4,)          flown: the drift the world adds a sample [m; own frame at k, yaw 0]
===============  ============  ==================================================================

With ``flown`` (SPEC 11) the plan ``U`` is the commands, and wherever the own motion enters (the
formation update, the effort, the own path) it is what the vehicle flies for them
(:func:`ndmpc.model.symbolic.flown_motion`: the velocity loop's lag and the drift); the rate
rows and the consistency term stay on the commands, which the plant's limits bound.

The robust formulation measures the formation errors in the formation's frame (V0's heading
less each vehicle's composed yaw offset, :func:`formation_error`), not the follower's, and its
cost adds ``options.root_weight`` times the formation term (24) against V0 through the
composed offset: each vehicle tracks its place in the whole formation as well as its leader,
so that a transient is not passed on, amplified, from leader to follower down a long chain
(string stability; a leader-predecessor scheme). Both were needed: either alone left a
20-vehicle column's errors growing from follower to follower.

A robust collision row keeps the whole straight segment between two samples clear, not only
its ends: with ``A, B`` the relative positions at h-1 and h, ``M`` their midpoint and ``L =
|B - A|``, every point P of the segment has ``|P| >= |M| - L/2``, so ``|M| - L/2 >= r`` (one
smooth row per step) keeps the vehicles ``r`` apart in between samples too. One more row per
other vehicle looks past the horizon (``options.lookahead_samples``, :func:`lookahead_distance`):
both extrapolated at their last velocities, the relative path stays ``r`` clear. A horizon of
p = 3 samples alone lets two vehicles converge at a speed they can no longer shed within the
rate limits by the time a row of the horizon binds (seen: groups crossing at 30 degrees came
within 0.11 m, with d_safe 0.75 m).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ndmpc.config import Scenario
from ndmpc.control.layout import (
    ProblemLayout,
    ProblemShape,
    braking,
    parameter_slices,
    problem_shape,
    step_change_m,
)
from ndmpc.model import symbolic as sym

# |e| is evaluated as sqrt(|e|^2 + eps) so that its derivative exists at e = 0; there the
# constraint is slack by d_contraction, so the smoothing (1e-6 m at most) never binds.
_NORM_EPS = 1e-12
S_REGULARISATION = 1e-3
W_CONTRACTION = 100.0  # exact penalty of t: far above (25d)'s multipliers (order 1 here)
W_SEPARATION = 1e4  # exact penalty of sigma: above what any formation term pays per metre
# an obstacle gives way to no one: its rows' slacks cost a hundred times a vehicle's (seen: a
# vehicle in a corridor, its conflict with a neighbour relaxed at the same price, relaxed the
# wall's row instead and came within 0.03 m of it), its look-ahead's ten times
W_OBSTACLE = 1e6
W_OBSTACLE_LOOKAHEAD = 1e5
# each slack also costs its square: a penalty that is only linear leaves the QP's Hessian
# singular in it, and DAQP then returns the slack a little below its bound (seen: -1.8e-7,
# failing the primal test); at a slack of 0 the square adds nothing, so exactness is kept
W_SLACK_CURVATURE = 1.0
_DIST_EPS = 1e-6  # sqrt(|v|^2 + eps): smooth at v = 0, 1e-3 m off at most


@dataclass
class LocalProblem(ProblemLayout):
    """The parametric NLP of (25): its layout (:class:`~ndmpc.control.layout.ProblemLayout`:
    bounds, parameters) and its expressions, decision vector ``x``, parameters ``p``, cost
    ``f`` and constraints ``g``."""

    x: ca.SX = field(kw_only=True)
    p: ca.SX = field(kw_only=True)
    f: ca.SX = field(kw_only=True)
    g: ca.SX = field(kw_only=True)


def expressions_digest(f: ca.SX, g: ca.SX) -> str:
    """A digest of an NLP's cost ``f`` and constraints ``g`` (and CasADi's version): a compiled
    artefact is valid for equal digests."""
    return hashlib.sha256(f"{f}|{g}|{ca.__version__}".encode()).hexdigest()[:16]


def agent_terms(
    scenario: Scenario,
    U: ca.SX,
    a: ca.SX,
    s: ca.SX,
    d0: ca.SX,
    d_des: ca.SX,
    u_lead: ca.SX,
    u_applied: ca.SX,
    u_prev_plan: ca.SX | None,
    contraction_slack: ca.SX | None = None,
    frame_angles: list[ca.SX] | None = None,
    motion: ca.SX | None = None,
) -> tuple[ca.SX, list[ca.SX], list[ca.SX]]:
    """Cost (24) and constraints (25d), (25g) of one agent over the horizon.

    ``U`` (4, p) own plan (column h is ``u[k+h|k]``), ``a`` and ``s`` (4,), ``d0`` and ``d_des``
    (4,), ``u_lead`` (4, p) the leader's inputs (parameters for an agent, decision variables
    in a centralised problem), ``u_applied`` (4,), ``u_prev_plan`` (4, p-1) or None for p = 1;
    ``contraction_slack`` (p,) the robust formulation's ``t``, subtracted from row h;
    ``frame_angles`` (p of them): the error measured in the formation's frame
    (:func:`formation_error`), not the follower's; ``motion`` (4, p): what the vehicle flies for
    ``U`` (SPEC 11), in the formation update and the effort (None: ``U`` itself, SPEC 1).

    Returns the cost, the rate-constraint rows (each (4,), bounded by ``+-Ts^2 a_max``) and
    the contraction rows (each scalar, ``<= 0``).
    """
    w = scenario.weights
    rho = np.asarray(w.rho, dtype=float)
    p_h = U.shape[1]
    f = 0
    g_rate, g_contr = [], []
    d = d0
    a_h = a  # a[h-1] = S^(h-1) a
    for h in range(p_h):
        u_h = U[:, h]
        m_h = u_h if motion is None else motion[:, h]  # how the vehicle moves over step h
        d_psi = d[3]
        # effort term: the paper's mu |u|^2, or (option) relative to the leader's input
        if scenario.effort_reference == "leader":
            effort = m_h - sym.rotate_body_to_earth(d_psi, u_lead[:, h])
        else:
            effort = m_h
        d = sym.formation_update(d, m_h, u_lead[:, h])  # d[k+h+1|k]
        e = formation_error(d, d_des, frame_angles[h]) if frame_angles is not None else d - d_des
        f += rho[0] * e[0] ** 2 + rho[1] * e[1] ** 2 + rho[2] * e[2] ** 2
        f += rho[3] * ca.sin(e[3] / 2) ** 2
        f += w.nu * ca.sumsqr(a_h) + w.mu * ca.sumsqr(effort)
        du = u_h - (u_applied if h == 0 else U[:, h - 1])
        f += w.sigma * ca.sumsqr(du)
        if h < p_h - 1:
            f += w.lambda_ * ca.sumsqr(u_h - u_prev_plan[:, h])
        g_rate.append(du)
        # contraction (25d), in the equivalent smooth form
        #   |e| <= |a_h| + dc  <=>  max(0, |e| - dc)^2 <= |a_h|^2
        # (both sides are >= 0): C1 everywhere, polynomial in (a, s), no norm of a.
        norm_e = ca.sqrt(ca.sumsqr(e[:3]) + _NORM_EPS)
        excess = ca.fmax(0, norm_e - scenario.safety.d_contraction_m)
        row = excess**2 - ca.sumsqr(a_h)
        g_contr.append(row if contraction_slack is None else row - contraction_slack[h])
        a_h = s * a_h
    # The cost reaches (a, s) only through a_h = S^h a; at a = 0 it is flat in s, a degenerate
    # optimum on which Newton-type solvers converge only linearly. A tiny pull of s towards the
    # middle of its range makes the optimum regular; it changes the cost by at most
    # S_REGULARISATION * s_max^2 / 4 and leaves U's optimum unchanged to solver tolerance.
    f += S_REGULARISATION * ca.sumsqr(s - scenario.safety.s_max / 2)
    if motion is not None:  # flown: where the heading stops, not only where the horizon ends
        f += rho[3] * ca.sin((e[3] + yaw_stop(scenario, motion[3, p_h - 1])) / 2) ** 2
    return f, g_rate, g_contr


def yaw_stop(scenario: Scenario, w: ca.SX) -> ca.SX:
    """How much further the heading turns after the horizon's end, turning at ``w`` [rad per
    sample] there, if the yaw command brakes at its rate limit from then on and the loop lags
    it (SPEC 11): ``w |w| / (2 du_max_psi)`` plus the lag's ``T / Ts`` samples of ``w`` [rad]
    (``|w|`` smoothed at 0). The flown cost weighs the heading error there too: a horizon of p
    samples sees a yaw turn's end only once it is too late to brake it (a vehicle at the yaw rate
    limit needs 15 samples to stop at the paper's limits, and a lagging loop more: without it the
    headings overshot by half a radian and oscillated for minutes). The sign: turning positive
    lowers ``d_psi = psi_leader - psi_own``."""
    du = float(scenario.du_max[3])
    lag = float(scenario.modelled_lag_s[3]) / scenario.sample_time_s
    return -(w * ca.sqrt(w**2 + 1e-12) / (2.0 * du) + lag * w)


def formation_error(d: ca.SX, d_des: ca.SX, angle: ca.SX) -> ca.SX:
    """The error of a displacement ``d`` (4,) [follower's frame] against ``d~``, its horizontal
    part measured in the formation's frame: ``R(angle) d_xy - d~_xy`` with ``angle`` the
    follower's heading less the heading the formation wants of it (``V0's heading - its composed
    yaw offset``, :func:`formation_angles`). Where the follower flies its desired heading it is
    the paper's ``d - d~``. In the follower's own frame (the paper's) a heading error alone
    swings the target around the leader by the offset's length times the error: metres for a
    vehicle far down a chain, which its follower then follows and amplifies; in the leader's
    frame the leader's heading error does the same. In the formation's frame neither does."""
    c, s = ca.cos(angle), ca.sin(angle)
    return ca.vertcat(c * d[0] - s * d[1] - d_des[0], s * d[0] + c * d[1] - d_des[1], d[2] - d_des[2], d[3] - d_des[3])


def root_displacements(U: ca.SX, root_d0: ca.SX, u_root: ca.SX) -> list[ca.SX]:
    """V0's displacement from this vehicle at k+1..k+p (follower's frame), along the plan ``U``
    (4, p) and V0's inputs ``u_root`` (4, p): the exact update (17)-(18)."""
    out, d = [], root_d0
    for h in range(U.shape[1]):
        d = sym.formation_update(d, U[:, h], u_root[:, h])
        out.append(d)
    return out


def formation_angles(root_d: list[ca.SX], root_des: ca.SX) -> list[ca.SX]:
    """Per step, this vehicle's heading less the one the formation wants of it:
    ``psi_i - (psi_0 - root_des_psi) = root_des_psi - d_root_psi``."""
    return [root_des[3] - d[3] for d in root_d]


def tracking_cost(scenario: Scenario, root_d: list[ca.SX], root_des: ca.SX, angles: list[ca.SX]) -> ca.SX:
    """The formation term of (24) against V0, ``sum_h <e[h]>^2`` with ``e`` its displacements
    ``root_d`` against the composed offset ``root_des``, in the formation's frame."""
    rho = np.asarray(scenario.weights.rho, dtype=float)
    f = 0
    for d, angle in zip(root_d, angles, strict=True):
        e = formation_error(d, root_des, angle)
        f += rho[0] * e[0] ** 2 + rho[1] * e[1] ** 2 + rho[2] * e[2] ** 2 + rho[3] * ca.sin(e[3] / 2) ** 2
    return f


def build_problem(scenario: Scenario, n_others: int, *, stage: str = "nominal", n_obstacles: int = 0) -> LocalProblem:
    """Build the NLP (25) for one agent that knows ``n_others`` other vehicles (and, robust,
    ``n_obstacles`` obstacles), in the scenario's formulation (``stage``: ``nominal``, or
    ``recovery`` for the robust one's separation-restoring solve).

    Weights, limits and distances come from the scenario and are baked into the expressions;
    everything that changes from sample to sample is a parameter.
    """
    shape = problem_shape(scenario, n_others, stage=stage, n_obstacles=n_obstacles)
    p_h = shape.horizon

    U = ca.SX.sym("U", 4, p_h)  # column h is u[k+h|k]
    a = ca.SX.sym("a", 4)
    s = ca.SX.sym("s", 4)
    t = ca.SX.sym("t", p_h) if shape.robust else None
    sigma = ca.SX.sym("sigma", shape.n_sigma) if stage == "recovery" else None
    x = ca.vertcat(ca.reshape(U, -1, 1), a, s, *([t] if t is not None else []), *([sigma] if sigma is not None else []))
    slices = parameter_slices(shape)
    P = ca.SX.sym("P", max(sl.stop for sl in slices.values()))

    def par(name: str) -> ca.SX:
        return P[slices[name]]

    u_prev_plan = ca.reshape(par("u_prev_plan"), 4, p_h - 1) if p_h > 1 else None
    # the own motion: the commands themselves (SPEC 1), or what the vehicle flies for them (SPEC 11)
    motion = sym.flown_motion(U, par("v_prev"), par("drift"), scenario.velocity_alpha) if shape.flown else U
    angles = root_d = None
    if shape.robust:
        root_d = root_displacements(motion, par("root_d0"), ca.reshape(par("u_root"), 4, p_h))
        angles = formation_angles(root_d, par("root_des"))
    f, g_rate, g_contr = agent_terms(
        scenario,
        U,
        a,
        s,
        par("d0"),
        par("d_des"),
        ca.reshape(par("u_leader"), 4, p_h),  # row-major (p, 4) -> column h
        par("u_applied"),
        u_prev_plan,
        contraction_slack=t,
        frame_angles=angles,
        motion=None if motion is U else motion,
    )
    if shape.robust:
        f += W_CONTRACTION * ca.sum1(t) + W_SLACK_CURVATURE * ca.sumsqr(t)
        f += par("root_on") * scenario.options.root_weight * tracking_cost(scenario, root_d, par("root_des"), angles)
        g_coll = robust_collision_rows(scenario, shape, motion, par, sigma) if n_others + shape.n_obstacles else []
        if sigma is not None:
            f += recovery_penalty(shape, sigma) + W_SLACK_CURVATURE * ca.sumsqr(sigma)
    else:
        g_coll = collision_rows(scenario, shape, U, par) if n_others else []
    g = ca.vertcat(*g_rate, *g_contr, *g_coll)
    lbx, ubx = _variable_bounds(scenario, shape)
    du_max = scenario.du_max
    lbg = np.concatenate([np.tile(-du_max, p_h), np.full(p_h, -np.inf), np.zeros(len(g_coll))])
    ubg = np.concatenate([np.tile(du_max, p_h), np.zeros(p_h), np.full(len(g_coll), np.inf)])
    return LocalProblem(scenario, shape, lbx, ubx, lbg, ubg, expressions_digest(f, g), x=x, p=P, f=f, g=g)


def recovery_penalty(shape: ProblemShape, sigma: ca.SX) -> ca.SX:
    """The recovery stage's exact penalty of its slacks: ``W_SEPARATION`` a metre for the
    vehicles' rows, ``W_OBSTACLE`` for the obstacles' and ``W_OBSTACLE_LOOKAHEAD`` for
    their look-ahead (layout: :attr:`ndmpc.control.layout.ProblemShape.n_sigma`)."""
    p_h = shape.horizon
    if not shape.n_obstacles:
        return W_SEPARATION * ca.sum1(sigma)
    return (
        W_SEPARATION * ca.sum1(sigma[:p_h])
        + W_OBSTACLE * ca.sum1(sigma[p_h : 2 * p_h])
        + W_OBSTACLE_LOOKAHEAD * sigma[2 * p_h]
    )


def _variable_bounds(scenario: Scenario, shape: ProblemShape) -> tuple[np.ndarray, np.ndarray]:
    """Box (25f) on U, a free, 0 <= s <= s_max (25c), slacks >= 0."""
    p_h, u_max = shape.horizon, scenario.u_max
    lbx = [np.tile(-u_max, p_h), np.full(4, -np.inf), np.zeros(4)]
    ubx = [np.tile(u_max, p_h), np.full(4, np.inf), np.full(4, scenario.safety.s_max)]
    slacks = shape.n_x - (4 * p_h + 8)
    return np.concatenate([*lbx, np.zeros(slacks)]), np.concatenate([*ubx, np.full(slacks, np.inf)])


def collision_rows(scenario: Scenario, shape: ProblemShape, U: ca.SX, par) -> list[ca.SX]:
    """The paper formulation's collision constraints (each ``>= 0``), against every other l:

    - ``one_step`` (21): ``|M (A d_li + B u_i)|^2 = |d_li_xy - u_i_xy|^2 >= (d_safe + sqrt(2) v_bar)^2``;
    - ``horizon``: at every step of the horizon, in i's frame at k, l's position predicted by its
      published plan against i's own, ``>= (d_safe + horizon_margin_m)^2``.

    A row is multiplied by l's ``others_active`` flag (0: l unknown, the row is void).
    """
    n, p_h = shape.n_others, shape.horizon
    others_d = ca.reshape(par("others_d"), 4, n)
    active = par("others_active")
    rows = []
    if shape.collision == "one_step":
        r = scenario.collision_radius_m
        for l in range(n):
            rel = others_d[0:2, l] - U[0:2, 0]
            rows.append(active[l] * (ca.sumsqr(rel) - r**2))
        return rows
    r = scenario.safety.d_safe_m + scenario.options.horizon_margin_m
    others_u = ca.reshape(par("others_u"), 4, p_h * n)
    own_track = own_positions(U)
    for l in range(n):
        pos = others_d[0:2, l]
        psi = others_d[3, l]
        for h in range(p_h):
            u_l = others_u[:, l * p_h + h]
            pos = pos + _rot2(psi, u_l[0:2])
            psi = psi + u_l[3]
            rows.append(active[l] * (ca.sumsqr(pos - own_track[h + 1]) - r**2))
    return rows


def own_positions(U: ca.SX) -> list[ca.SX]:
    """This vehicle's horizontal positions at k..k+p along its plan ``U`` (4, p), in its own
    frame at k (the first is the origin): the kinematics (14) rolled out symbolically."""
    own_pos = ca.SX.zeros(2)
    own_psi = 0
    track = [own_pos]
    for h in range(U.shape[1]):
        own_pos = own_pos + _rot2(own_psi, U[0:2, h])
        own_psi = own_psi + U[3, h]
        track.append(own_pos)
    return track


def robust_collision_rows(
    scenario: Scenario, shape: ProblemShape, motion: ca.SX, par, sigma: ca.SX | None
) -> list[ca.SX]:
    """The robust formulation's collision rows (each ``>= 0``) for the own ``motion`` (4, p)
    (the plan, or what the vehicle flies for it: SPEC 11), l by l and step by step:
    ``|M| - L/2 - r_lh (+ sigma_h)``, the segment between samples h-1 and h kept clear (module
    docstring), against l's predicted path ``others_pos`` with radius ``others_r``.

    An obstacle slot (after the ``n_others`` vehicles') holds a segment, ``obstacles_ext`` from
    the point its path gives (0: a disc), and one row a step: the step's end at least
    ``sqrt(r^2 + (L + delta)^2 / 4)`` from the obstacle's segment, ``L`` the step's length and
    ``delta`` (:func:`~ndmpc.control.layout.step_change_m`) the most a step's length can exceed the one before; and for
    the first step one more, where the vehicle is now at ``sqrt(r^2 + L^2/4)``. Both ends of
    every step of length ``L`` are then at least ``sqrt(r^2 + L^2/4)`` away (the first end by
    the row before), and so no point between them comes within
    ``r``: were one within ``r`` of some point c of the obstacle, the end nearer to c's foot on
    the step would be within ``sqrt(r^2 + L^2/4)`` of c. ``|M| - L/2`` would hold too, but a
    vehicle pressed against a wall by a place behind it could then slide along the wall only
    where the pull along it exceeds half the push into it (seen: stuck at a slanted wall's end);
    this bound costs a sliding vehicle about ``(L + delta)^2 / 8r`` of room, not ``L/2``. Its
    look-ahead has two rows: the segment's point nearest the horizon's end kept clear of the
    straight relative path (exact for a disc, moving or not), and the vehicle able to brake
    before the whole segment (:func:`obstacle_lookahead`; a wall met at a slant)."""
    n, p_h = shape.n_others, shape.horizon
    slots = n + shape.n_obstacles
    pos = ca.reshape(par("others_pos"), 2 * (p_h + 1), slots)  # column l: x0, y0, x1, y1, ...
    radius = ca.reshape(par("others_r"), p_h, slots)
    active = par("others_active")
    ext = ca.reshape(par("obstacles_ext"), 2, shape.n_obstacles) if shape.n_obstacles else None
    own = own_positions(motion)
    lookahead = scenario.options.lookahead_samples
    delta = step_change_m(scenario)
    brake = braking(scenario)
    rows = []
    for l in range(slots):
        rel = [pos[2 * h : 2 * h + 2, l] - own[h] for h in range(p_h + 1)]
        e = ext[:, l - n] if l >= n else None
        for h in range(1, p_h + 1):
            chord = rel[h] - rel[h - 1]
            if e is None:  # a vehicle: |M| - L/2 >= r
                mid = 0.5 * (rel[h - 1] + rel[h])
                row = (
                    ca.sqrt(ca.sumsqr(mid) + _DIST_EPS) - 0.5 * ca.sqrt(ca.sumsqr(chord) + _DIST_EPS) - radius[h - 1, l]
                )
                rows.append(active[l] * (row if sigma is None else row + sigma[h - 1]))
                continue
            # an obstacle: the step's end at sqrt(r^2 + (L + delta)^2 / 4) from it (docstring)
            length = ca.sqrt(ca.sumsqr(chord) + _DIST_EPS)
            ends = [(rel[h], delta)] if h > 1 else [(rel[0], 0.0), (rel[1], delta)]  # now: this step's own
            for end, extra in ends:
                near = end + _segment_t(-end, e) * e  # from the vehicle to the obstacle's nearest point
                row = ca.sqrt(ca.sumsqr(near) + _DIST_EPS) - ca.sqrt(
                    radius[h - 1, l] ** 2 + 0.25 * (length + extra) ** 2
                )
                rows.append(active[l] * (row if sigma is None else row + sigma[p_h + h - 1]))
        if lookahead:
            start = rel[p_h] if e is None else rel[p_h] + _segment_t(-rel[p_h], e) * e
            ahead = [lookahead_distance(start, rel[p_h] - rel[p_h - 1], lookahead) - radius[p_h - 1, l]]
            if e is not None:  # an obstacle: and whether the vehicle can still brake before it
                ahead.append(obstacle_lookahead(rel[p_h], own[p_h] - own[p_h - 1], e, radius[p_h - 1, l], brake))
            for row in ahead:  # a vehicle's shares its last step's slack; an obstacle's have their own
                if sigma is not None:
                    row = row + (sigma[p_h - 1] if e is None else sigma[2 * p_h])
                rows.append(active[l] * row)
    return rows


def _segment_t(w: ca.SX, e: ca.SX) -> ca.SX:
    """Where along the segment ``e`` (2,) the point ``w`` (2,) (relative to its first end) is
    nearest, in 0..1 (0 for a point: ``e = 0``)."""
    return ca.fmin(1, ca.fmax(0, ca.dot(w, e) / (ca.sumsqr(e) + _DIST_EPS)))


def obstacle_lookahead(start: ca.SX, step: ca.SX, e: ca.SX, r: ca.SX, brake: tuple[float, float]) -> ca.SX:
    """The braking row of an obstacle slot's look-ahead (``>= 0``: clear): whether the vehicle,
    at the horizon's end, can still brake before the obstacle. With ``c`` the obstacle's nearest
    point to the vehicle there (its whole segment, from ``start`` (2,), the point of its path at
    the horizon's end seen from the vehicle, along ``e`` (2,)), ``d`` its distance and ``v`` the
    vehicle's own speed towards it (``step`` (2,), its last step in its frame at k), the row is

        d - r - v+^2 / (2 du) - lag v+         (v+ = max(0, v), smoothed)

    the room left once the approach is braked at the rate limit ``du`` through a loop lagging
    ``lag`` samples (``brake``, :func:`ndmpc.control.layout.braking`). It grows with the
    distance and shrinks with the approach speed, so no relaxed solve gains by speeding up (a
    row on points sampled along the straight path did: their spacing grew with the speed, and a
    recovery solve flew through a wall faster to spread them). A vehicle sliding along a wall
    approaches it at 0. The obstacle's own motion is the other look-ahead row's
    (:func:`robust_collision_rows`): braking does not stop what comes at the vehicle."""
    du, lag = brake
    near = start + _segment_t(-start, e) * e  # the obstacle's nearest point, from the vehicle
    d = ca.sqrt(ca.sumsqr(near) + _DIST_EPS)
    v = ca.dot(step, near) / d  # the vehicle's speed towards it
    approach = 0.5 * (v + ca.sqrt(v**2 + _DIST_EPS))
    return d - r - approach**2 / (2.0 * du) - lag * approach


def lookahead_distance(start: ca.SX, step: ca.SX, samples: int) -> ca.SX:
    """The least distance over the straight relative path ``start + t step``, ``0 <= t <=
    samples`` (the other seen from this vehicle at the horizon's end, ``start`` (2,), moving by
    ``step`` (2,) a sample: both extrapolated at their last velocities): the exact distance from
    the origin to that segment, smoothed at 0 like the other rows (module docstring)."""
    chord = samples * step
    t = ca.fmin(1, ca.fmax(0, -ca.dot(start, chord) / (ca.sumsqr(chord) + _DIST_EPS)))
    return ca.sqrt(ca.sumsqr(start + t * chord) + _DIST_EPS)


def _rot2(psi: ca.SX, v: ca.SX) -> ca.SX:
    c, s = ca.cos(psi), ca.sin(psi)
    return ca.vertcat(c * v[0] - s * v[1], s * v[0] + c * v[1])
