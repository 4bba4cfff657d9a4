"""The paper's figures from a flight record: Fig. 3 (trajectories) and Fig. 4 (displacements)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display is needed or wanted
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ndmpc.output.record import FlightRecord  # noqa: E402


def frozen_samples(steps: int) -> list[int]:
    """The samples at which the formation is drawn: 0, K/2 and K (0, 175, 350 in the paper)."""
    return sorted({0, steps // 2, steps})


def _colours(n: int) -> list:
    cmap = plt.get_cmap("tab10")
    return [cmap(i % 10) for i in range(n)]


def figure3(record: FlightRecord, path: str | Path) -> None:
    """Trajectories projected on the Y-X and X-Z planes, formation frozen at 0, K/2, K."""
    q = record.q
    ids = [int(v) for v in record.ids]
    colours = ["black", *_colours(len(ids) - 1)]
    row = {v: n for n, v in enumerate(ids)}
    fig, (ax_yx, ax_xz) = plt.subplots(1, 2, figsize=(13, 6))
    for n, vid in enumerate(ids):
        label = "V0 (virtual leader)" if vid == 0 else f"V{vid}"
        style = "--" if vid == 0 else "-"
        ax_yx.plot(q[:, n, 1], q[:, n, 0], style, color=colours[n], lw=1.2, label=label)
        ax_xz.plot(q[:, n, 0], q[:, n, 2], style, color=colours[n], lw=1.2, label=label)
    for k in frozen_samples(record.steps):
        for n in range(len(ids)):
            ax_yx.plot(q[k, n, 1], q[k, n, 0], "o", color=colours[n], ms=5)
            ax_xz.plot(q[k, n, 0], q[k, n, 2], "o", color=colours[n], ms=5)
            lead = int(record.leaders[n])
            if lead > 0:  # leader-follower links between real vehicles
                m = row[lead]
                ax_yx.plot(q[k, [n, m], 1], q[k, [n, m], 0], ":", color="grey", lw=0.8)
        ax_yx.annotate(f"k={k}", (q[k, 0, 1], q[k, 0, 0]), textcoords="offset points", xytext=(6, 6), fontsize=8)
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
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure4(record: FlightRecord, path: str | Path) -> None:
    """The four components of every ``d_ji[k]`` (column: follower) against the desired values."""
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
    fig.savefig(path, dpi=110)
    plt.close(fig)
