"""The paper's figures from a flight record: Fig. 3 (trajectories) and Fig. 4 (displacements).

Fig. 4 is the paper's per-vehicle panels for up to :data:`PANELS_UP_TO` followers; beyond that
(a 100-vehicle flight's panels were a 33,110 x 990 pixel image) it shows what a person can read
at any size: the worst, median and 10-90 % band of the followers' position and heading errors
over time, the median error of each depth of the leader tree, and the minimum separation.
Each function draws into a new figure and returns it, or saves it to ``path`` and closes it.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
from matplotlib.figure import Figure

matplotlib.use("Agg")  # files only: no display is needed or wanted
import matplotlib.pyplot as plt
import numpy as np

from ndmpc.config import Scenario, obstacle_extent
from ndmpc.model import horizontal_separations
from ndmpc.output.record import FlightRecord

PANELS_UP_TO = 8  #: followers drawn one panel column each in Fig. 4; more get the banded summary
LEGEND_UP_TO = 12  # vehicles named one by one in Fig. 3's legend


def frozen_samples(steps: int) -> list[int]:
    """The samples at which the formation is drawn: 0, K/2 and K (0, 175, 350 in the paper)."""
    return sorted({0, steps // 2, steps})


def _colours(n: int) -> list:
    cmap = plt.get_cmap("tab10")
    return [cmap(i % 10) for i in range(n)]


def _finish(fig: Figure, path: str | Path | None) -> Figure | None:
    if path is None:
        return fig
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return None


def figure3(record: FlightRecord, path: str | Path | None = None, scenario: Scenario | None = None) -> Figure | None:
    """Trajectories projected on the Y-X and X-Z planes, formation frozen at 0, K/2, K; with
    ``scenario``, its obstacles too (static ones filled, moving ones' tracks dotted, each
    placed at the frozen samples)."""
    q = record.q
    ids = [int(v) for v in record.ids]
    colours = ["black", *_colours(len(ids) - 1)]
    row = {v: n for n, v in enumerate(ids)}
    fig, (ax_yx, ax_xz) = plt.subplots(1, 2, figsize=(13, 6))
    named = len(ids) <= LEGEND_UP_TO
    lw = 1.2 if named else 0.6
    for n, vid in enumerate(ids):
        label = "V0 (virtual leader)" if vid == 0 else (f"V{vid}" if named else ("followers" if n == 1 else None))
        style = "--" if vid == 0 else "-"
        ax_yx.plot(q[:, n, 1], q[:, n, 0], style, color=colours[n], lw=lw, label=label)
        ax_xz.plot(q[:, n, 0], q[:, n, 2], style, color=colours[n], lw=lw, label=label)
    for k in frozen_samples(record.steps):
        for n in range(len(ids)):
            ax_yx.plot(q[k, n, 1], q[k, n, 0], "o", color=colours[n], ms=5)
            ax_xz.plot(q[k, n, 0], q[k, n, 2], "o", color=colours[n], ms=5)
            lead = int(record.leaders[n])
            if lead > 0:  # leader-follower links between real vehicles
                m = row[lead]
                ax_yx.plot(q[k, [n, m], 1], q[k, [n, m], 0], ":", color="grey", lw=0.8)
        ax_yx.annotate(f"k={k}", (q[k, 0, 1], q[k, 0, 0]), textcoords="offset points", xytext=(6, 6), fontsize=8)
    if scenario is not None and scenario.obstacles:
        _draw_obstacles(ax_yx, ax_xz, scenario, record)
    ax_yx.set_xlabel("y [m]")
    ax_yx.set_ylabel("x [m]")
    ax_yx.set_title("(a) trajectories projected on the Y-X plane")
    ax_yx.set_aspect("equal", adjustable="datalim")
    ax_yx.invert_xaxis()  # y points left of x, as seen from above
    ax_xz.set_xlabel("x [m]")
    ax_xz.set_ylabel("z [m]")
    ax_xz.set_title("(b) trajectories projected on the X-Z plane")
    for ax in (ax_yx, ax_xz):
        ax.grid(True, alpha=0.3)
    ax_yx.legend(loc="best", fontsize=8)
    fig.suptitle("Fig. 3: formation frozen at k = " + ", ".join(map(str, frozen_samples(record.steps))))
    fig.tight_layout()
    return _finish(fig, path)


OBSTACLE_FACE = (0.55, 0.4, 0.3, 0.45)


def _draw_obstacles(ax_yx, ax_xz, scenario: Scenario, record: FlightRecord) -> None:
    """Fig. 3's obstacles: discs and walls on the Y-X plane (y right to left, as the axes),
    their vertical extents on the X-Z plane."""
    from matplotlib.patches import Circle, Polygon, Rectangle

    z_top = float(np.nanmax(record.q[..., 2])) + 5.0
    for ob in scenario.obstacles:
        lo, hi = obstacle_extent(ob)
        lo, hi = (0.0 if np.isinf(lo) else lo), (z_top if np.isinf(hi) else hi)
        if ob.kind == "wall":
            (x0, y0), (x1, y1) = ob.ends
            n = np.array([-(y1 - y0), x1 - x0]) / np.hypot(x1 - x0, y1 - y0) * 0.5 * ob.thickness_m
            corners = [(x0 + n[0], y0 + n[1]), (x1 + n[0], y1 + n[1]), (x1 - n[0], y1 - n[1]), (x0 - n[0], y0 - n[1])]
            ax_yx.add_patch(Polygon([(y, x) for x, y in corners], closed=True, color=OBSTACLE_FACE, lw=0))
            ax_xz.add_patch(
                Rectangle(
                    (min(x0, x1) - 0.5 * ob.thickness_m, lo),
                    abs(x1 - x0) + ob.thickness_m,
                    hi - lo,
                    color=OBSTACLE_FACE,
                    lw=0,
                )
            )
            continue
        if ob.moving:
            j = scenario.moving_obstacles.index(ob_index(scenario, ob))
            track = record.obstacle_track[:, j]
            ax_yx.plot(track[:, 1], track[:, 0], ":", color=OBSTACLE_FACE[:3], lw=1.0)
            places = [track[k] for k in frozen_samples(record.steps)]
        else:
            c = ob.center
            places = [np.array([c[0], c[1], c[2] if ob.kind == "sphere" else 0.0])]
        for at in places:
            ax_yx.add_patch(Circle((at[1], at[0]), ob.radius_m, color=OBSTACLE_FACE, lw=0))
            if ob.kind == "sphere":
                ax_xz.add_patch(Circle((at[0], at[2]), ob.radius_m, color=OBSTACLE_FACE, lw=0))
            else:
                ax_xz.add_patch(
                    Rectangle((at[0] - ob.radius_m, lo), 2 * ob.radius_m, hi - lo, color=OBSTACLE_FACE, lw=0)
                )


def ob_index(scenario: Scenario, ob) -> int:
    """The index of ``ob`` in ``scenario.obstacles`` (by identity)."""
    return next(n for n, o in enumerate(scenario.obstacles) if o is ob)


def figure4(record: FlightRecord, path: str | Path | None = None) -> Figure | None:
    """The four components of every ``d_ji[k]`` (column: follower) against the desired values;
    beyond :data:`PANELS_UP_TO` followers, :func:`figure4_summary`."""
    if record.d.shape[1] > PANELS_UP_TO:
        return figure4_summary(record, path)
    d = record.d
    n_veh = d.shape[1]
    colours = _colours(n_veh)
    names = ["d_x [m]", "d_y [m]", "d_z [m]", "d_psi [rad]"]
    k = np.arange(d.shape[0])
    fig, axes = plt.subplots(4, n_veh, figsize=(3.0 * n_veh + 1, 9), sharex=True, squeeze=False)
    for col in range(n_veh):
        vid, lead = int(record.ids[col + 1]), int(record.leaders[col + 1])
        for comp in range(4):
            ax = axes[comp, col]
            ax.plot(k, np.full_like(k, record.d_des[col, comp], dtype=float), color="black", lw=1.0)
            ax.plot(k, d[:, col, comp], color=colours[col], lw=1.2)
            ax.grid(True, alpha=0.3)
            if col == 0:
                ax.set_ylabel(names[comp])
        axes[0, col].set_title(f"V{vid} from V{lead}")
        axes[-1, col].set_xlabel("k")
    fig.suptitle("Fig. 4: displacement components (black: desired)")
    fig.tight_layout()
    return _finish(fig, path)


def depths(record: FlightRecord) -> np.ndarray:
    """(N,) each follower's depth in the leader tree (1: it follows V0)."""
    leader_of = {int(v): int(l) for v, l in zip(record.ids[1:], record.leaders[1:], strict=True)}
    out = []
    for vid in record.ids[1:]:
        d, v = 0, int(vid)
        while v != 0:
            v, d = leader_of[v], d + 1
        out.append(d)
    return np.array(out, dtype=int)


def figure4_summary(record: FlightRecord, path: str | Path | None = None) -> Figure | None:
    """Fig. 4 for a formation of any size: (a) position error ``|e_xyz|`` and (b) heading error
    ``|e_psi|`` over time, worst and median over the followers with their 10-90 % band; (c) the
    median position error of each depth of the leader tree; (d) the minimum separation."""
    e = record.d - record.d_des[None]
    pos = np.linalg.norm(e[..., :3], axis=-1)  # (K + 1, N)
    yaw = np.abs((e[..., 3] + np.pi) % (2 * np.pi) - np.pi)
    k = np.arange(pos.shape[0])
    fig, ((ax_p, ax_y), (ax_d, ax_s)) = plt.subplots(2, 2, figsize=(13, 8), sharex=True)
    for ax, err, unit, title in (
        (ax_p, pos, "m", "(a) position error |e_xyz|"),
        (ax_y, yaw, "rad", "(b) heading error |e_psi|"),
    ):
        lo, med, hi = np.percentile(err, [10, 50, 90], axis=1)
        ax.fill_between(k, lo, hi, color="tab:blue", alpha=0.25, lw=0, label="10-90 % of the followers")
        ax.plot(k, med, color="tab:blue", lw=1.2, label="median")
        ax.plot(k, err.max(axis=1), color="tab:red", lw=1.0, label="worst")
        ax.set_ylabel(f"[{unit}]")
        ax.set_title(title)
        ax.set_yscale("symlog", linthresh=1e-2)
        ax.legend(fontsize=8, loc="upper right")
    depth = depths(record)
    colours = plt.get_cmap("viridis")(np.linspace(0, 0.9, depth.max()))
    for d in range(1, depth.max() + 1):
        ax_d.plot(
            k,
            np.median(pos[:, depth == d], axis=1),
            color=colours[d - 1],
            lw=1.2,
            label=f"depth {d} ({int((depth == d).sum())})",
        )
    ax_d.set_yscale("symlog", linthresh=1e-2)
    ax_d.set_ylabel("[m]")
    ax_d.set_title("(c) median position error by depth in the leader tree")
    ax_d.legend(fontsize=8, loc="upper right", ncol=2)
    sep = np.array([horizontal_separations(record.q[j, 1:]).min() for j in k])
    ax_s.plot(k, sep, color="black", lw=1.2)
    ax_s.set_ylabel("[m]")
    ax_s.set_title("(d) minimum horizontal separation between two vehicles")
    for ax in (ax_p, ax_y, ax_d, ax_s):
        ax.grid(True, alpha=0.3)
    for ax in (ax_d, ax_s):
        ax.set_xlabel("k")
    fig.suptitle(f"Fig. 4, {pos.shape[1]} followers: errors against their desired displacements")
    fig.tight_layout()
    return _finish(fig, path)
