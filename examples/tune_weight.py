"""Tune one weight and compare two flights: the paper's case study with its position weight rho,
and with four times that weight (stiffer position tracking, the same heading weight).

    python examples/tune_weight.py [OUT_FOLDER]      (default: runs/examples)

Prints each flight's worst final error and minimum separation, and writes the two flights'
largest position error over time, side by side, to OUT_FOLDER/tune_weight.png.
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import ndmpc


def main(out: Path) -> None:
    base = ndmpc.load("paper")
    rho = list(base.weights.rho)
    stiff = ndmpc.load(base, name="paper-stiff", weights={"rho": [4 * r for r in rho[:3]] + rho[3:]})
    flights = {"rho as in the paper": ndmpc.simulate(base), "rho x 4 (position)": ndmpc.simulate(stiff)}
    fig, ax = plt.subplots(figsize=(8, 4))
    for label, result in flights.items():
        worst = max(e["position_m"] for e in result.final_error.values())
        print(f"{label}: worst final position error {worst:.3f} m, min separation {result.min_separation_m:.2f} m")
        ax.plot(result.t, np.linalg.norm(result.errors[..., :3], axis=-1).max(axis=1), label=label)
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("largest |e_xyz| over the followers [m]")
    ax.grid(True, alpha=0.3)
    ax.legend()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "tune_weight.png", dpi=100)
    print(f"wrote {out / 'tune_weight.png'}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("runs/examples"))
