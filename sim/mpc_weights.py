"""Paper vs tuned MPC weights on the paper scenario: path figure and a metrics table.

The paper's weights (Q = 1, R = 1000) read in SI units make the condensed Hessian almost
exactly 2000 I, so the MPC barely moves the wheels; this script shows what that does to
tracking, beside the tuned weights (Q = 50, R = 1), on the dry road and over the paper's
low-friction patch, for 4wisd-dyc with oracle forces (the controllers' upper bound).

    python sim/mpc_weights.py --out docs/figures   # writes mpc-weights.png and .json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jax4wis import closed_loop, metrics, mpc, scenarios
from jax4wis.apps import plots
from jax4wis.dyc import DYCConfig
from jax4wis.params import VehicleParams


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs/figures", help="folder for the PNG and JSON")
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated time (default 10)")
    ap.add_argument("--mu-low", type=float, nargs="+", default=[0.85, 0.2],
                    help="friction of the patch, one run per value (0.85: a dry road)")
    a = ap.parse_args(argv)
    if not a.seconds > 0:
        ap.error("--seconds must be > 0")
    if not all(0.0 < m <= 1.5 for m in a.mu_low):
        ap.error("--mu-low values must lie in (0, 1.5]")
    os.makedirs(a.out, exist_ok=True)

    params = VehicleParams()
    cfg = closed_loop.LoopConfig(controller="4wisd-dyc", estimator="oracle",
                                 dyc=DYCConfig(mu_mode="oracle"))
    n = int(round(a.seconds / cfg.plant.control_dt))
    sets = {"paper (Q=1, R=1000)": mpc.MPCWeights(), "tuned (Q=50, R=1)": mpc.TUNED}
    runs = [(wn, w, m) for wn, w in sets.items() for m in a.mu_low]
    weights = jax.tree.map(lambda *v: jnp.stack([jnp.asarray(x, jnp.float32) for x in v]),
                           *[r[1] for r in runs])
    scen = jax.tree.map(lambda *v: jnp.stack(v),
                        *[scenarios.paper_scenario(mu_low=m) for _, _, m in runs])
    sim = jax.jit(jax.vmap(lambda w, sc: closed_loop.simulate(params, w, sc, n, cfg)[1]))
    t0 = time.perf_counter()
    logs = jax.block_until_ready(sim(weights, scen))
    wall = time.perf_counter() - t0
    scene = scenarios.paper_scenario().scene
    speed = float(scenarios.paper_scenario().speed)
    rows = []
    for i, (wn, _, m) in enumerate(runs):
        log = jax.tree.map(lambda v, i=i: np.asarray(v[i]), logs)
        r = metrics.compute(log, scene, speed, params, cfg.plant.control_dt, a.seconds)
        rows.append({"weights": wn, "mu_low": m, **r})
        print(f"{wn:22} mu_low {m:4.2f}: max departure {r['max_departure_m']:6.2f} m, "
              f"clearance {r['min_obstacle_clearance_m']:6.2f} m, left road {r['left_road']}, "
              f"QP not converged {r['qp_not_converged_steps']}/{n}")

    # what the reference itself asks of the tires: a_y = v^2 kappa along the APF path
    # (over the paper's 10 s, whatever --seconds is), before, on and after the patch
    road = scenarios.paper_scenario().road
    lo, hi = float(np.ravel(road.patch_x0)[0]), float(np.ravel(road.patch_x1)[0])
    xd, yd = metrics.reference_path(scene, speed, 10.0, cfg.plant.control_dt)
    a_y = speed**2 * np.abs(np.gradient(np.arctan(np.gradient(yd, xd)), xd))
    demand = {name: float(a_y[sel].max()) for name, sel in (
        ("before_patch", xd < lo), ("on_patch", (xd >= lo) & (xd < hi)),
        ("after_patch", (xd >= hi) & (xd < speed * 10.0)))}
    print("reference peak lateral acceleration [m/s^2]: "
          + ", ".join(f"{k} {v:.2f}" for k, v in demand.items())
          + f" (mu g on a 0.2 patch: {0.2 * params.g:.2f})")

    x_ref, y_ref = metrics.reference_path(scene, speed, a.seconds, cfg.plant.control_dt)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(a.mu_low), 1, figsize=(10, 3.2 * len(a.mu_low)), squeeze=False)
    for k, m in enumerate(a.mu_low):
        ax = axes[k, 0]
        plots.scene_panel(ax, scene, scenarios.paper_scenario(mu_low=m).road, x_ref, y_ref)
        for i, (wn, _, mm) in enumerate(runs):
            if mm == m:
                ax.plot(np.asarray(logs.x[i]), np.asarray(logs.y[i]), label=wn)
        ax.set_ylim(float(scene.edge_right) - 3, float(scene.edge_left) + 3)
        ax.set_xlim(0, float(np.max(x_ref[x_ref <= speed * a.seconds])))
        ax.set(xlabel="X [m]", ylabel="Y [m]",
               title=f"4wisd-dyc, oracle forces, patch mu {m:g} (black: road edges)")
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    png = os.path.join(a.out, "mpc-weights.png")
    fig.savefig(png, dpi=110)
    with open(os.path.join(a.out, "mpc-weights.json"), "w") as f:
        args = sys.argv[1:] if argv is None else argv
        json.dump({"command": " ".join(["python sim/mpc_weights.py", *args]),
                   "seconds": a.seconds, "wall_s": round(wall, 2),
                   "reference_peak_lateral_acceleration_m_s2": demand, "runs": rows}, f, indent=1)
    print(f"-> {png}")


if __name__ == "__main__":
    main()
