"""The local problem (25) of one agent, built once as a parametric NLP.

Decision vector ``x = [U (p x 4, row-major), a (4), s (4)]``:
``U[h] = u[k+h|k]`` the plan in normalised units [body frame], ``a`` the auxiliary vector and
``s`` the diagonal of ``S``.

Parameter vector, packed by :meth:`LocalProblem.pack` (all in the follower's frame at k):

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
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ndmpc.config import Scenario
from ndmpc.model import symbolic as sym

# |e| is evaluated as sqrt(|e|^2 + eps) so that its derivative exists at e = 0; there the
# constraint is slack by d_contraction, so the smoothing (1e-6 m at most) never binds.
_NORM_EPS = 1e-12
S_REGULARISATION = 1e-3


@dataclass(frozen=True)
class ProblemShape:
    """What the NLP's structure depends on (the compiled artefact is cached by this)."""

    horizon: int
    n_others: int
    effort_reference: str
    collision: str

    @property
    def n_x(self) -> int:
        return 4 * self.horizon + 8


@dataclass
class LocalProblem:
    """The parametric NLP of (25) with its bounds, and how to pack its parameters."""

    scenario: Scenario
    shape: ProblemShape
    x: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    slices: dict[str, slice] = field(default_factory=dict)

    def pack(
        self,
        *,
        d0: np.ndarray,
        d_des: np.ndarray,
        u_leader: np.ndarray,
        u_applied: np.ndarray,
        u_prev_plan: np.ndarray,
        others_d: np.ndarray,
        others_active: np.ndarray,
        others_u: np.ndarray | None = None,
    ) -> np.ndarray:
        """Pack the information of sample k into the parameter vector (shapes as the table)."""
        parts = [d0, d_des, u_leader, u_applied, u_prev_plan, others_d, others_active]
        if self.shape.collision == "horizon":
            if others_u is None:
                raise ValueError("collision: horizon needs the others' inputs (others_u)")
            parts.append(others_u)
        return np.concatenate([np.asarray(a, dtype=float).ravel() for a in parts])

    def hash(self) -> str:
        """A digest of the NLP's expressions: a compiled artefact is valid for equal digests."""
        text = f"{self.f}|{self.g}|{ca.__version__}"
        return hashlib.sha256(text.encode()).hexdigest()[:16]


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
) -> tuple[ca.SX, list[ca.SX], list[ca.SX]]:
    """Cost (24) and constraints (25d), (25g) of one agent over the horizon.

    ``U`` (4, p) own plan (column h is ``u[k+h|k]``), ``a`` and ``s`` (4,), ``d0`` and ``d_des``
    (4,), ``u_lead`` (4, p) the leader's inputs (parameters for an agent, decision variables
    in a centralised problem), ``u_applied`` (4,), ``u_prev_plan`` (4, p-1) or None for p = 1.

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
        d_psi = d[3]
        # effort term: the paper's mu |u|^2, or (option) relative to the leader's input
        if scenario.options.effort_reference == "leader":
            effort = u_h - sym.rotate_body_to_earth(d_psi, u_lead[:, h])
        else:
            effort = u_h
        d = sym.formation_update(d, u_h, u_lead[:, h])  # d[k+h+1|k]
        e = d - d_des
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
        g_contr.append(excess**2 - ca.sumsqr(a_h))
        a_h = s * a_h
    # The cost reaches (a, s) only through a_h = S^h a; at a = 0 it is flat in s, a degenerate
    # optimum on which Newton-type solvers converge only linearly. A tiny pull of s towards the
    # middle of its range makes the optimum regular; it changes the cost by at most
    # S_REGULARISATION * s_max^2 / 4 and leaves U's optimum unchanged to solver tolerance.
    f += S_REGULARISATION * ca.sumsqr(s - scenario.safety.s_max / 2)
    return f, g_rate, g_contr


def build_problem(scenario: Scenario, n_others: int) -> LocalProblem:
    """Build the NLP (25) for one agent that knows ``n_others`` other vehicles.

    Weights, limits and distances come from the scenario and are baked into the expressions;
    everything that changes from sample to sample is a parameter.
    """
    p_h = scenario.horizon
    opts = scenario.options
    shape = ProblemShape(p_h, n_others, opts.effort_reference, opts.collision)

    U = ca.SX.sym("U", 4, p_h)  # column h is u[k+h|k]
    a = ca.SX.sym("a", 4)
    s = ca.SX.sym("s", 4)
    x = ca.vertcat(ca.reshape(U, -1, 1), a, s)
    slices = parameter_slices(shape)
    P = ca.SX.sym("P", max(sl.stop for sl in slices.values()))

    def par(name: str) -> ca.SX:
        return P[slices[name]]

    u_prev_plan = ca.reshape(par("u_prev_plan"), 4, p_h - 1) if p_h > 1 else None
    f, g_rate, g_contr = agent_terms(scenario, U, a, s, par("d0"), par("d_des"),
                                     ca.reshape(par("u_leader"), 4, p_h),  # row-major (p, 4) -> column h
                                     par("u_applied"), u_prev_plan)
    g_coll = collision_rows(scenario, shape, U, par) if n_others else []
    g = ca.vertcat(*g_rate, *g_contr, *g_coll)
    u_max = scenario.u_max
    du_max = scenario.du_max
    lbx = np.concatenate([np.tile(-u_max, p_h), np.full(4, -np.inf), np.zeros(4)])
    ubx = np.concatenate([np.tile(u_max, p_h), np.full(4, np.inf), np.full(4, scenario.safety.s_max)])
    lbg = np.concatenate([np.tile(-du_max, p_h), np.full(p_h, -np.inf), np.zeros(len(g_coll))])
    ubg = np.concatenate([np.tile(du_max, p_h), np.zeros(p_h), np.full(len(g_coll), np.inf)])
    return LocalProblem(scenario, shape, x, P, f, g, lbx, ubx, lbg, ubg, slices)


def parameter_slices(shape: ProblemShape) -> dict[str, slice]:
    """Where each parameter of the module docstring's table sits in the parameter vector."""
    p_h, n = shape.horizon, shape.n_others
    names_sizes = [("d0", 4), ("d_des", 4), ("u_leader", 4 * p_h), ("u_applied", 4), ("u_prev_plan", 4 * (p_h - 1)),
                   ("others_d", 4 * n), ("others_active", n)]
    if shape.collision == "horizon":
        names_sizes.append(("others_u", 4 * p_h * n))
    slices: dict[str, slice] = {}
    offset = 0
    for name, size in names_sizes:
        slices[name] = slice(offset, offset + size)
        offset += size
    return slices


def collision_rows(scenario: Scenario, shape: ProblemShape, U: ca.SX, par) -> list[ca.SX]:
    """The collision constraints (each ``>= 0``), against every other vehicle l:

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
    own_pos = ca.SX.zeros(2)
    own_psi = 0
    own_track = []
    for h in range(p_h):
        own_pos = own_pos + _rot2(own_psi, U[0:2, h])
        own_psi = own_psi + U[3, h]
        own_track.append(own_pos)
    for l in range(n):
        pos = others_d[0:2, l]
        psi = others_d[3, l]
        for h in range(p_h):
            u_l = others_u[:, l * p_h + h]
            pos = pos + _rot2(psi, u_l[0:2])
            psi = psi + u_l[3]
            rows.append(active[l] * (ca.sumsqr(pos - own_track[h]) - r**2))
    return rows


def _rot2(psi: ca.SX, v: ca.SX) -> ca.SX:
    c, s = ca.cos(psi), ca.sin(psi)
    return ca.vertcat(c * v[0] - s * v[1], s * v[0] + c * v[1])
