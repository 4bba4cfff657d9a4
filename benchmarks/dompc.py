"""The local problem as a do-mpc user would set it up (for ``benchmarks.solver``).

do-mpc builds an NMPC from a model (states, inputs, time-varying parameters), a stage and a
terminal cost, bounds and nonlinear constraints, and solves it with Ipopt in ``make_step``.
Its problems have no decision variables outside the model's inputs, so the auxiliary vector
``a`` and ``S`` of (25b)-(25d) cannot be expressed; everything else is the same: the exact
formation update (17) as the model, cost (24) without its ``nu`` term, box (25f), rate (25g)
against the applied input, and collision (21) on the first step. It is therefore a *nearby*
problem, and its times are what a user reaching for do-mpc would get, not a same-solution
comparison.

States ``x = [d (4), u_last (4)]``; input ``u (4)``; time-varying parameters per step: the
leader's input, this agent's previous plan with a weight (0 on the last step), the desired
displacement, and the other vehicles' displacements with a flag that is 1 on the first step.
"""

from __future__ import annotations

import contextlib
import io
import warnings

import casadi as ca
import numpy as np

from ndmpc.config import Scenario
from ndmpc.control.layout import ProblemLayout
from ndmpc.model import symbolic as sym


class DoMpcAgent:
    """One agent's do-mpc controller; ``solve(params)`` takes the packed parameters of
    :class:`~ndmpc.control.layout.ProblemLayout` and returns (success, first input)."""

    def __init__(self, scenario: Scenario, problem: ProblemLayout) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # do-mpc warns about its optional features
            import do_mpc
        self.sc, self.pr = scenario, problem
        p, n = scenario.horizon, problem.shape.n_others
        w = scenario.weights
        rho = np.asarray(w.rho, dtype=float)
        model = do_mpc.model.Model("discrete", "SX")
        d = model.set_variable("_x", "d", (4, 1))
        u_last = model.set_variable("_x", "u_last", (4, 1))
        u = model.set_variable("_u", "u", (4, 1))
        u_lead = model.set_variable("_tvp", "u_lead", (4, 1))
        u_prev = model.set_variable("_tvp", "u_prev", (4, 1))
        w_prev = model.set_variable("_tvp", "w_prev")
        d_des = model.set_variable("_tvp", "d_des", (4, 1))
        others = model.set_variable("_tvp", "others", (max(n, 1), 2))
        first = model.set_variable("_tvp", "first")
        model.set_rhs("d", sym.formation_update(d, u, u_lead))
        model.set_rhs("u_last", u)
        e = d - d_des
        err = rho[0] * e[0] ** 2 + rho[1] * e[1] ** 2 + rho[2] * e[2] ** 2 + rho[3] * ca.sin(e[3] / 2) ** 2
        model.set_expression("err", err)
        model.set_expression(
            "effort", w.mu * ca.sumsqr(u) + w.sigma * ca.sumsqr(u - u_last) + w.lambda_ * w_prev * ca.sumsqr(u - u_prev)
        )
        r2 = scenario.collision_radius_m**2
        model.set_expression(
            "collision", first * (r2 - ca.sum2((others - ca.repmat(u[:2].T, others.shape[0], 1)) ** 2))
        )
        model.set_expression("rate", u - u_last)
        model.setup()
        mpc = do_mpc.controller.MPC(model)
        mpc.set_param(
            n_horizon=p,
            t_step=1.0,
            store_full_solution=False,
            nlpsol_opts={"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0},
        )
        # the stage cost at step 0 includes e(d[k]), a constant: it shifts the cost, not the optimum
        mpc.set_objective(lterm=model.aux["err"] + model.aux["effort"], mterm=model.aux["err"])
        mpc.bounds["lower", "_u", "u"] = -scenario.u_max
        mpc.bounds["upper", "_u", "u"] = scenario.u_max
        mpc.set_nl_cons("rate_up", model.aux["rate"], ub=scenario.du_max)
        mpc.set_nl_cons("rate_lo", -model.aux["rate"], ub=scenario.du_max)
        mpc.set_nl_cons("collision", model.aux["collision"], ub=np.zeros((max(n, 1), 1)))
        self._tvp = mpc.get_tvp_template()
        mpc.set_tvp_fun(lambda _t: self._tvp)
        with contextlib.redirect_stdout(io.StringIO()):
            mpc.setup()
            mpc.x0 = np.zeros(8)
            mpc.set_initial_guess()
        self.mpc = mpc

    def solve(self, params: np.ndarray) -> tuple[bool, np.ndarray]:
        sl, p = self.pr.slices, self.sc.horizon
        n = self.pr.shape.n_others
        u_lead = params[sl["u_leader"]].reshape(p, 4)
        u_prev = params[sl["u_prev_plan"]].reshape(p - 1, 4) if p > 1 else np.zeros((0, 4))
        others = params[sl["others_d"]].reshape(n, 4)[:, :2] if n else np.zeros((1, 2))
        active = params[sl["others_active"]] if n else np.zeros(1)
        far = np.where(active[:, None] > 0, others, 1e3)  # an unknown vehicle: no constraint
        t = self._tvp
        for h in range(p + 1):
            t["_tvp", h, "u_lead"] = ca.DM(u_lead[min(h, p - 1)])
            t["_tvp", h, "u_prev"] = ca.DM(u_prev[h] if h < p - 1 else np.zeros(4))
            t["_tvp", h, "w_prev"] = 1.0 if h < p - 1 else 0.0
            t["_tvp", h, "d_des"] = ca.DM(params[sl["d_des"]])
            t["_tvp", h, "others"] = ca.DM(far)
            t["_tvp", h, "first"] = 1.0 if h == 0 else 0.0
        x0 = np.concatenate([params[sl["d0"]], params[sl["u_applied"]]])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            u0 = self.mpc.make_step(x0)
        return bool(self.mpc.solver_stats["success"]), np.asarray(u0).ravel()
