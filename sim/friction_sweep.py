"""Friction sweep: the paper's scene with its low-friction patch swept from ice to dry.

One compiled closed loop (4wisd-dyc, oracle tire forces, the default MPC (the paper's
weights at a 0.05 s prediction step), the APF planned for the nominal road, the DYC
bounding r_des by the true friction) vmapped over the patch friction; metrics per run;
a JSON table and a figure of the departure from the APF path against friction, with
the paths. A starting point: edit the scene, the controller or the metric here.

    python sim/friction_sweep.py --out runs/friction-sweep            # 8 values, 6 s
    python sim/friction_sweep.py --n 16 --seconds 10 --out runs/fs16  # finer, longer
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from jax4wis import closed_loop, dyc, metrics, mpc, scenarios
from jax4wis.params import VehicleParams


def sweep_fn(params, n_steps, cfg):
    """``logs = f(scenario batch)``: the closed loop vmapped over scenarios, compiled once
    for the batch shape (one XLA program for the whole sweep)."""
    one = lambda scen: closed_loop.simulate(params, mpc.MPCWeights(), scen, n_steps, cfg)[1]  # noqa: E731
    return jax.jit(jax.vmap(one))


def draw_scene(ax, scene, spec, x_ref, y_ref):
    """Road edges, the low-friction patch of ``spec``, the obstacle box and the APF path."""
    import matplotlib.pyplot as plt
    ax.axvspan(spec["patch_x0_m"], spec["patch_x1_m"], color="tab:blue", alpha=0.12,
               label="low-friction patch")
    ol, ow = float(scene.obstacle_length), float(scene.obstacle_width)
    ax.add_patch(plt.Rectangle((float(scene.obstacle_x) - ol / 2, float(scene.obstacle_y) - ow / 2),
                               ol, ow, color="tab:red", alpha=0.6, label="obstacle"))
    for e in (float(scene.edge_right), float(scene.edge_left)):
        ax.axhline(e, color="k", lw=1.5)
    ax.plot(x_ref, y_ref, "--", color="tab:green", label="APF reference")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split(
        "\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/friction-sweep", help="folder for the JSON and PNG")
    ap.add_argument("--n", type=int, default=8, help="number of friction values (default 8)")
    ap.add_argument("--mu-min", type=float, default=0.1, help="lowest patch friction [-]")
    ap.add_argument("--mu-max", type=float, default=0.85,
                    help="highest patch friction [-] (0.85: the dry road around the patch)")
    ap.add_argument("--seconds", type=float, default=6.0,
                    help="simulated time [s] (default 6: past the obstacle at 60 m and the "
                         "patch at 45-85 m, at 80 km/h)")
    a = ap.parse_args(argv)
    if a.n < 1 or not a.seconds > 0 or not 0 < a.mu_min <= a.mu_max <= 1.5:
        ap.error("need --n >= 1, --seconds > 0 and 0 < --mu-min <= --mu-max <= 1.5")
    os.makedirs(a.out, exist_ok=True)

    params = VehicleParams()
    # stop_off_road: a car that has left the road stops holding the batch's vmapped QP
    # loop (its outcome is decided); departures are measured up to that moment
    cfg = closed_loop.LoopConfig(controller="4wisd-dyc", estimator="oracle",
                                 dyc=dyc.DYCConfig(mu_mode="oracle"), stop_off_road=True)
    dt = cfg.plant.control_dt
    n_steps = int(round(a.seconds / dt))
    mus = np.linspace(a.mu_min, a.mu_max, a.n)
    specs = [{**scenarios.PAPER, "mu_low": float(m)} for m in mus]
    t0 = time.perf_counter()
    logs = jax.block_until_ready(sweep_fn(params, n_steps, cfg)(scenarios.batch(specs)))
    wall = time.perf_counter() - t0   # compile + run

    base = scenarios.from_spec(scenarios.PAPER)   # the scene and speed all runs share
    speed = float(base.speed)
    rows = []
    for i, m in enumerate(mus):
        log = jax.tree.map(lambda v, i=i: np.asarray(v[i]), logs)
        r = metrics.compute(log, base.scene, speed, params, dt, a.seconds)
        rows.append({"mu_low": float(m), **{k: r[k] for k in (
            "max_departure_m", "left_road", "collision", "min_obstacle_clearance_m",
            "max_abs_beta_deg", "qp_not_converged_steps")}})
        print(f"mu_low {m:4.2f}: max departure {r['max_departure_m']:6.2f} m, clearance "
              f"{r['min_obstacle_clearance_m']:6.2f} m, left road {r['left_road']}, "
              f"collision {r['collision']}")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(10, 7))
    dep = [r["max_departure_m"] for r in rows]
    ax0.plot(mus, dep, "o-")
    lost = np.array([r["left_road"] for r in rows])
    if any(lost):
        ax0.plot(mus[lost], np.asarray(dep)[lost], "rx", ms=10, label="left the road")
        ax0.legend()
    ax0.set(xlabel="patch friction mu_low [-]", ylabel="max departure from APF path [m]",
            title="4wisd-dyc, oracle forces, paper MPC weights, paper scene")
    ax0.grid(alpha=0.3)
    x_ref, y_ref = metrics.reference_path(base.scene, speed, a.seconds, dt)
    draw_scene(ax1, base.scene, scenarios.PAPER, x_ref, y_ref)
    colours = plt.cm.viridis(np.linspace(0, 1, a.n))
    for i, m in enumerate(mus):
        ax1.plot(np.asarray(logs.x[i]), np.asarray(logs.y[i]), color=colours[i], lw=1,
                 label=f"mu {m:.2f}")
    ax1.set(xlabel="X [m]", ylabel="Y [m]", xlim=(0, float(np.max(logs.x))),
            ylim=(float(base.scene.edge_right) - 3, float(base.scene.edge_left) + 3))
    ax1.legend(fontsize=7, ncol=4, loc="upper right")
    fig.tight_layout()
    fig.savefig(os.path.join(a.out, "friction-sweep.png"), dpi=110)
    plt.close(fig)
    with open(os.path.join(a.out, "friction-sweep.json"), "w") as f:
        json.dump({"scene": scenarios.PAPER, "seconds": a.seconds, "controller": cfg.controller,
                   "estimator": cfg.estimator, "mpc_weights": "mpc.MPCWeights() (the paper's)",
                   "wall_s": round(wall, 2), "runs": rows}, f, indent=1)
    print(f"-> {a.out}/friction-sweep.json, friction-sweep.png ({wall:.1f} s)")
    return rows


if __name__ == "__main__":
    main()
