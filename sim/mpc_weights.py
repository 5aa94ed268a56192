"""MPC settings compared on the paper's scene and on random scenes: path figure and table.

Four settings, 4wisd-dyc with oracle forces (the controllers' upper bound), the oracle
friction bound and planner (as ``reproduce``):

* ``paper``: Q = 1, R = 1000 and the toe term at a 0.05 s prediction step (the default);
* ``paper-0.01``: the same weights at a 0.01 s prediction step (a 0.16 s horizon), the
  paper read literally with its 100 Hz control period;
* ``tuned``: Q = 50, R = 1 at 0.01 s with the toe term (``mpc.TUNED``, ``--weights tuned``);
* ``tuned-no-toe``: the same without the toe term (the earlier default).

The paper's scene is run on the dry road and with its 0.2 patch; ``--scenes N`` adds N
random scenes of ``scenarios.SWEEP`` drawn from another stream than reproduce's sweep.

    python sim/mpc_weights.py --out docs/figures   # writes mpc-weights.png and .json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import numpy as np

from jax4wis import closed_loop, hostcpu, metrics, mpc, scenarios, units
from jax4wis.apps import plots
from jax4wis.dyc import DYCConfig
from jax4wis.params import VehicleParams

#: name -> (prediction step [s], weights)
SETTINGS = {
    "paper": (0.05, mpc.MPCWeights()),
    "paper-0.01": (0.01, mpc.MPCWeights()),
    "tuned": (0.01, mpc.TUNED),
    "tuned-no-toe": (0.01, mpc.TUNED.replace(toe=0.0)),
}
#: the random stream of the extra scenes (reproduce's sweep uses 7)
STREAM = 11


def _row(log, scen, speed, params, dt, seconds):
    """Metrics of one run, or ``{"nonfinite": True}`` for a run that went non-finite."""
    if not metrics.finite(log):
        return {"nonfinite": True}
    r = metrics.compute(log, scen.scene, speed, params, dt, seconds)
    d = np.rad2deg(np.asarray(log.delta[-1], np.float64))
    return {**r, "final_toe_deg": [float(d[0] - d[1]), float(d[2] - d[3])],
            "max_steer_deg": float(np.rad2deg(np.max(np.abs(log.delta))))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs/figures", help="folder for the PNG and JSON")
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated time (default 10)")
    ap.add_argument("--mu-low", type=float, nargs="+", default=[0.85, 0.2],
                    help="friction of the paper scene's patch, one run per value (0.85: dry)")
    ap.add_argument("--scenes", type=int, default=64,
                    help="random scenes of scenarios.SWEEP per setting (default 64; 0: none)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random scenes")
    a = ap.parse_args(argv)
    if not a.seconds > 0:
        ap.error("--seconds must be > 0")
    if not all(0.0 < m <= 1.5 for m in a.mu_low):
        ap.error("--mu-low values must lie in (0, 1.5]")
    if a.scenes < 0:
        ap.error("--scenes must be >= 0")
    os.makedirs(a.out, exist_ok=True)

    params = VehicleParams()
    base = closed_loop.LoopConfig(controller="4wisd-dyc", estimator="oracle",
                                  stop_off_road=True, dyc=DYCConfig(mu_mode="oracle"))
    dt = base.plant.control_dt
    n = int(round(a.seconds / dt))
    paper = [scenarios.paper_scenario(mu_low=m, planner="oracle") for m in a.mu_low]
    specs = scenarios.sample(scenarios.SWEEP, a.scenes, a.seed, STREAM)
    extra = [scenarios.from_spec(sp, planner="oracle") for sp in specs]
    scens = paper + extra
    batch = scenarios.stack(scens)
    rows, paths, t0 = [], {}, time.perf_counter()
    for dt_pred in sorted({v[0] for v in SETTINGS.values()}):
        cfg = dataclasses.replace(base, mpc=dataclasses.replace(base.mpc, dt_pred=dt_pred))
        sim = hostcpu.jit(jax.vmap(lambda w, sc: closed_loop.simulate(params, w, sc, n, cfg)[1],
                                   in_axes=(None, 0)))
        for name, (dp, w) in SETTINGS.items():
            if dp != dt_pred:
                continue
            logs = jax.tree.map(np.asarray, jax.block_until_ready(sim(w, batch)))
            paths[name] = (logs.x[:len(paper)], logs.y[:len(paper)])
            for i, sc in enumerate(scens):
                log = jax.tree.map(lambda v, i=i: v[i], logs)
                r = _row(log, sc, float(sc.speed), params, dt, a.seconds)
                where = ({"scene": "paper", "mu_low": a.mu_low[i]} if i < len(paper)
                         else {"scene": "random", "spec": specs[i - len(paper)]})
                rows.append({"setting": name, "dt_pred_s": dp,
                             "weights": {k: float(v) for k, v in vars(w).items()},
                             **where, **r})
    wall = time.perf_counter() - t0

    summary = {}
    for name in SETTINGS:
        rp = [r for r in rows if r["setting"] == name and r["scene"] == "paper"]
        rr = [r for r in rows if r["setting"] == name and r["scene"] == "random"]
        # metrics.summarize: rates over all scenes, a non-finite run counted off the road
        s = metrics.summarize(None if r.get("nonfinite") else r for r in rr) if rr else None
        toe = [r["final_toe_deg"] for r in rr if not r.get("nonfinite")]
        summary[name] = {
            "paper": [{k: r.get(k) for k in ("mu_low", "nonfinite", "max_departure_m",
                                             "collision", "left_road", "final_toe_deg",
                                             "max_steer_deg", "qp_not_converged_steps")
                       if k in r} for r in rp],
            "random": None if not rr else {
                "scenes": s["runs"], "nonfinite": s["nonfinite_runs"],
                "on_road_no_collision": s["on_road_no_collision_rate"],
                "collision_rate": s["collision_rate"],
                "median_max_departure_m": s["median_max_departure_m"],
                "max_abs_final_toe_deg": float(np.max(np.abs(toe))) if toe else None}}
        for r in rp:
            if r.get("nonfinite"):
                print(f"{name:13} paper mu_low {r['mu_low']:4.2f}: went non-finite")
                continue
            print(f"{name:13} paper mu_low {r['mu_low']:4.2f}: max departure "
                  f"{r['max_departure_m']:5.2f} m, collision {r['collision']}, left road "
                  f"{r['left_road']}, toe {r['final_toe_deg'][0]:+.2f}/{r['final_toe_deg'][1]:+.2f} "
                  f"deg, max steer {r['max_steer_deg']:.1f} deg")
        s = summary[name]["random"]
        if s:
            f = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
            print(f"{name:13} {s['scenes']} random scenes: on road, no collision "
                  f"{f(s['on_road_no_collision'])}, median max departure "
                  f"{f(s['median_max_departure_m'])} m, max |toe| "
                  f"{f(s['max_abs_final_toe_deg'])} deg"
                  + (f", {s['nonfinite']} non-finite" if s["nonfinite"] else ""))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    scene, speed = paper[0].scene, float(paper[0].speed)
    x_ref, y_ref = metrics.reference_path(scene, speed, a.seconds, dt)
    fig, axes = plt.subplots(len(a.mu_low), 1, figsize=(10, 3.2 * len(a.mu_low)), squeeze=False)
    styles = {"paper": "-", "paper-0.01": "--", "tuned": "-.", "tuned-no-toe": ":"}
    for k, m in enumerate(a.mu_low):
        ax = axes[k, 0]
        x_k, y_k = metrics.reference_path(paper[k].scene, speed, a.seconds, dt)
        plots.scene_panel(ax, paper[k].scene, paper[k].road, x_k, y_k)
        for name, (xs, ys) in paths.items():
            ax.plot(xs[k], ys[k], styles[name], label=name)
        ax.set_ylim(float(scene.edge_right) - 3, float(scene.edge_left) + 3)
        ax.set_xlim(0, float(np.max(x_ref[x_ref <= speed * a.seconds])))
        ax.set(xlabel="X [m]", ylabel="Y [m]",
               title=f"4wisd-dyc, oracle forces, patch mu {m:g} (black: road edges)")
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    fig.tight_layout()
    png = os.path.join(a.out, "mpc-weights.png")
    fig.savefig(png, dpi=110)
    with open(os.path.join(a.out, "mpc-weights.json"), "w") as f:
        args = sys.argv[1:] if argv is None else argv
        json.dump({"command": " ".join(["python sim/mpc_weights.py", *args]),
                   "seconds": a.seconds, "wall_s": round(wall, 2), "speed_kmh": float(units.to_kmh(speed)),
                   "summary": summary, "runs": rows}, f, indent=1)
    print(f"-> {png}")


if __name__ == "__main__":
    main()
