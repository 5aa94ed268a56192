"""Mass sweep: the paper's scene driven by cars from 20 % lighter to 40 % heavier.

One compiled closed loop (4wisd-dyc, oracle tire forces, the default MPC (the paper's
weights at a 0.05 s prediction step), the APF planned for the nominal road, the DYC
bounding r_des by the true friction) vmapped over a VehicleParams pytree whose only
batched leaf is ``mass``. Everything else is held: the yaw inertia ``iz``, the CG
position and height, the tires. So the added mass is a payload at the CG (a point mass
there adds nothing to ``iz``), and what ``VehicleParams`` derives from the mass follows
it: the static loads, the sprung mass and its CG height, and the corner springs and
dampers (set by a fixed ride frequency and damping ratio). The MPC and the DYC use the
same parameters as the plant, so they know the mass. JSON and a figure of the departure
from the APF path and the peak yaw rate against mass.

    python sim/mass_sweep.py --out runs/mass-sweep                  # 7 masses, 6 s
    python sim/mass_sweep.py --mu-low 0.85 --out runs/mass-dry      # on a dry road
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jax4wis import closed_loop, dyc, metrics, mpc, scenarios
from jax4wis.params import VehicleParams, axes_like


def sweep_fn(params, scen, n_steps, cfg):
    """``logs = f(params batch)``: the closed loop vmapped over the params pytree, with
    only ``mass`` batched (``axes_like``: None on every other leaf), compiled once."""
    one = lambda p: closed_loop.simulate(p, mpc.MPCWeights(), scen, n_steps, cfg)[1]  # noqa: E731
    return jax.jit(jax.vmap(one, in_axes=(axes_like(params, mass=0),)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split(
        "\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/mass-sweep", help="folder for the JSON and PNG")
    ap.add_argument("--n", type=int, default=7, help="number of masses (default 7)")
    ap.add_argument("--min-change", type=float, default=-20.0,
                    help="lightest car, change of VehicleParams().mass [%%] (default -20)")
    ap.add_argument("--max-change", type=float, default=40.0,
                    help="heaviest car, change of the mass [%%] (default +40)")
    ap.add_argument("--mu-low", type=float, default=scenarios.PAPER["mu_low"],
                    help="friction of the paper scene's patch [-] (default 0.2)")
    ap.add_argument("--seconds", type=float, default=6.0,
                    help="simulated time [s] (default 6: past the obstacle and the patch)")
    a = ap.parse_args(argv)
    if a.n < 1 or not a.seconds > 0 or not -50 < a.min_change <= a.max_change:
        ap.error("need --n >= 1, --seconds > 0 and -50 < --min-change <= --max-change")
    if not 0 < a.mu_low <= 1.5:
        ap.error("--mu-low must lie in (0, 1.5]")
    os.makedirs(a.out, exist_ok=True)

    nominal = VehicleParams()
    masses = float(nominal.mass) * (1 + np.linspace(a.min_change, a.max_change, a.n) / 100)
    # one pytree with a (n,) mass leaf and scalar leaves elsewhere: vmapped, it is n cars
    batch = nominal.replace(mass=jnp.asarray(masses, jnp.result_type(float)))
    cfg = closed_loop.LoopConfig(controller="4wisd-dyc", estimator="oracle",
                                 dyc=dyc.DYCConfig(mu_mode="oracle"), stop_off_road=True)
    dt = cfg.plant.control_dt
    n_steps = int(round(a.seconds / dt))
    spec = {**scenarios.PAPER, "mu_low": a.mu_low}
    scen = scenarios.from_spec(spec)
    t0 = time.perf_counter()
    logs = jax.block_until_ready(sweep_fn(nominal, scen, n_steps, cfg)(batch))
    wall = time.perf_counter() - t0   # compile + run

    rows = []
    for i, m in enumerate(masses):
        p = nominal.replace(mass=float(m))
        log = jax.tree.map(lambda v, i=i: np.asarray(v[i]), logs)
        r = metrics.compute(log, scen.scene, float(scen.speed), p, dt, a.seconds)
        rows.append({
            "mass_kg": float(m), "max_departure_m": r["max_departure_m"],
            "peak_yaw_rate_deg_s": float(np.rad2deg(np.max(np.abs(log.r)))),
            "left_road": r["left_road"], "collision": r["collision"],
            "min_obstacle_clearance_m": r["min_obstacle_clearance_m"],
            "max_abs_beta_deg": r["max_abs_beta_deg"],
            "qp_not_converged_steps": r["qp_not_converged_steps"],
            # what VehicleParams derives from the mass, to see that it moved with it
            "m_sprung_kg": float(p.m_sprung), "h_s_m": float(p.h_s),
            "iz_kg_m2": float(p.iz), "spring_rate_front_N_m": float(p.spring_rate[0]),
            "understeer_gradient_s2_m": float(p.understeer_gradient)})
        print(f"mass {m:7.1f} kg: max departure {r['max_departure_m']:5.2f} m, peak yaw rate "
              f"{rows[-1]['peak_yaw_rate_deg_s']:5.1f} deg/s, left road {r['left_road']}")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for k, (key, label) in enumerate((("max_departure_m", "max departure from APF path [m]"),
                                      ("peak_yaw_rate_deg_s", "peak |yaw rate| [deg/s]"))):
        ax[k].plot(masses, [r[key] for r in rows], "o-")
        ax[k].axvline(float(nominal.mass), color="0.6", ls=":", label="VehicleParams().mass")
        ax[k].set(xlabel="vehicle mass [kg]", ylabel=label)
        ax[k].grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.suptitle(f"4wisd-dyc, oracle forces, paper MPC weights, paper scene, patch mu "
                 f"{a.mu_low:g}")
    fig.tight_layout()
    fig.savefig(os.path.join(a.out, "mass-sweep.png"), dpi=110)
    plt.close(fig)
    with open(os.path.join(a.out, "mass-sweep.json"), "w") as f:
        json.dump({"scene": spec, "seconds": a.seconds, "nominal_mass_kg": float(nominal.mass),
                   "held": "iz, CG position and height, tires; the controllers know the mass",
                   "wall_s": round(wall, 2), "runs": rows}, f, indent=1)
    print(f"-> {a.out}/mass-sweep.json, mass-sweep.png ({wall:.1f} s)")
    return rows


if __name__ == "__main__":
    main()
