"""The estimators' options compared: side-slip (observer or the paper's eq. 21-22) and
the friction the controllers assume (nominal, estimated, oracle), in the closed loop.

4wisd-dyc with the default MPC, on the paper's scene and on ``--scenes`` random scenes of
``scenarios.SWEEP`` drawn from another stream than reproduce's sweep; every setting runs
the same scenes. The settings (name: estimator, side-slip, friction, noise case):

* ``lstm/observer``, ``lstm/integrate``, ``lstm/mu-estimated``: the shipped LSTM, case-1
  noise;
* ``oracle/mu-oracle``, ``oracle/mu-estimated``, ``oracle/mu-nominal``: true forces;
* ``ekf-mf/mu-oracle``, ``ekf-mf/mu-estimated``: the Magic-Formula EKF, case-1 noise.

"mu-oracle" gives the DYC the true friction under the car and the planner the map 1 s
ahead (as reproduce); "mu-estimated" gives both ``jax4wis.friction``'s estimate (the
planner at the car, no look-ahead); "mu-nominal" 0.85 to both.

    python sim/estimator_options.py --out docs/figures   # estimator-options.json and .md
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

from jax4wis import closed_loop, dyc, feasibility, hostcpu, lstm, metrics, mpc, scenarios
from jax4wis.params import VehicleParams

#: name -> (estimator, side-slip, DYC friction mode, planner, noise case)
SETTINGS = {
    "lstm/observer": ("lstm", "observer", "oracle", "oracle", 1),
    "lstm/integrate": ("lstm", "integrate", "oracle", "oracle", 1),
    "lstm/mu-estimated": ("lstm", "observer", "estimated", "nominal", 1),
    "oracle/mu-oracle": ("oracle", "observer", "oracle", "oracle", 0),
    "oracle/mu-estimated": ("oracle", "observer", "estimated", "nominal", 0),
    "oracle/mu-nominal": ("oracle", "observer", "nominal", "nominal", 0),
    "ekf-mf/mu-oracle": ("ekf-mf", "observer", "oracle", "oracle", 1),
    "ekf-mf/mu-estimated": ("ekf-mf", "observer", "estimated", "nominal", 1),
}
#: the random stream of the scenes (reproduce's sweep uses 7, sim/mpc_weights.py 11)
STREAM = 13


def loop_config(name) -> closed_loop.LoopConfig:
    est, side, mu, _, noise = SETTINGS[name]
    return closed_loop.LoopConfig(
        controller="4wisd-dyc", estimator=est, noise_case=noise, stop_off_road=True,
        sideslip=side, dyc=dyc.DYCConfig(mu_mode=mu),
        plan_friction="estimated" if mu == "estimated" else "scene")


def _row(log, scen, speed, params, dt, seconds, mu_mode):
    """Metrics, and the mean |assumed - true friction| on the low-mu road (the assumed one
    is the estimate or the nominal; none with the oracle friction, which is exact). A run
    that went non-finite has only ``{"nonfinite": True}``."""
    if not metrics.finite(log):
        return {"nonfinite": True}
    m = metrics.compute(log, scen.scene, speed, params, dt, seconds)
    live = np.asarray(log.off_road) == 0
    mu, mu_hat = np.asarray(log.mu, np.float64).mean(-1), np.asarray(log.mu_hat, np.float64)
    low = live & (mu < 0.8)
    err = (float(np.mean(np.abs(mu_hat - mu)[low]))
           if low.any() and mu_mode != "oracle" else None)
    return {**m, "mean_abs_mu_error_on_low_mu": err}


def _summary(rows):
    """``metrics.summarize`` of the rows (a non-finite run counts as off the road), with
    counts and the friction error."""
    s = metrics.summarize(None if r.get("nonfinite") else r for r in rows)
    n = s["runs"]
    mu_err = [r["mean_abs_mu_error_on_low_mu"] for r in rows
              if r.get("mean_abs_mu_error_on_low_mu") is not None]
    return {"scenes": n, "on_road_no_collision": s["on_road_no_collision_rate"],
            "collisions": round(s["collision_rate"] * n),
            "left_road": round(s["left_road_rate"] * n), "nonfinite": s["nonfinite_runs"],
            "median_max_departure_m": s["median_max_departure_m"],
            "median_max_beta_error_deg": s["median_max_beta_error_deg"],
            "median_rmse_fy_N": s["median_mean_fy_rmse_N"],
            "median_mu_error_on_low_mu": float(np.median(mu_err)) if mu_err else None}


def markdown(res) -> str:
    lines = ["| setting | paper: max departure [m] | paper: collision / left road | "
             "paper: max side-slip error [deg] | feasible random scenes | on road, no "
             "collision | median max departure [m] | median max side-slip error [deg] | "
             "median mean Fy RMSE [N] | median friction error on the low-mu road |",
             "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    f = lambda v, nd=2: "n/a" if v is None else f"{v:.{nd}f}"  # noqa: E731
    for name, s in res["summary"].items():
        p, r = s["paper"], s["random_feasible"]
        rr = ([r["scenes"], f(r["on_road_no_collision"], 3), f(r["median_max_departure_m"]),
               f(r["median_max_beta_error_deg"]), f(r["median_rmse_fy_N"], 0),
               f(r["median_mu_error_on_low_mu"])] if r else ["0"] + [""] * 5)
        pp = (["non-finite", "", ""] if p.get("nonfinite") else
              [f"{p['max_departure_m']:.2f}", f"{p['collision']} / {p['left_road']}",
               f(p["max_beta_error_deg"])])
        lines.append(f"| {name} | " + " | ".join(pp + [str(v) for v in rr]) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs/figures", help="folder for the JSON and table")
    ap.add_argument("--seconds", type=float, default=8.0, help="simulated time (default 8)")
    ap.add_argument("--scenes", type=int, default=128,
                    help="random scenes of scenarios.SWEEP (default 128; 0: the paper's only)")
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS),
                    metavar="NAME", help=f"which settings (default all: {', '.join(SETTINGS)})")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random scenes")
    a = ap.parse_args(argv)
    if not a.seconds > 0:
        ap.error("--seconds must be > 0")
    if a.scenes < 0:
        ap.error("--scenes must be >= 0")
    os.makedirs(a.out, exist_ok=True)

    params = VehicleParams()
    est = lstm.load(lstm.DEFAULT_WEIGHTS)[0]
    specs = scenarios.sample(scenarios.SWEEP, a.scenes, a.seed, STREAM)
    res = {"command": " ".join(["python sim/estimator_options.py",
                                *(sys.argv[1:] if argv is None else argv)]),
           "seconds": a.seconds, "settings": {}, "summary": {}, "runs": {}}
    t0 = time.perf_counter()
    for name in a.settings:
        cfg = loop_config(name)
        planner = SETTINGS[name][3]
        scens = [scenarios.paper_scenario(planner=planner)]
        scens += [scenarios.from_spec(sp, planner=planner) for sp in specs]
        scens = [s.replace(noise_seed=jnp.asarray(a.seed * 100003 + i, s.noise_seed.dtype),
                           noise_gain=jnp.asarray(1.0 if cfg.noise_case else 0.0,
                                                  s.speed.dtype))
                 for i, s in enumerate(scens)]
        n = int(round(a.seconds / cfg.plant.control_dt))
        sim = hostcpu.jit(jax.vmap(lambda sc: closed_loop.simulate(
            params, mpc.MPCWeights(), sc, n, cfg,
            est if cfg.estimator == "lstm" else None)[1]))
        t1 = time.perf_counter()
        logs = jax.tree.map(np.asarray, jax.block_until_ready(sim(scenarios.stack(scens))))
        rows = []
        for i, sc in enumerate(scens):
            log = jax.tree.map(lambda v, i=i: v[i], logs)
            r = _row(log, sc, float(sc.speed), params, cfg.plant.control_dt, a.seconds,
                     cfg.dyc.mu_mode)
            lb = feasibility.label(sc.speed, sc.scene, sc.road) if i else None
            rows.append({"scene": "paper" if i == 0 else specs[i - 1],
                         "feasible": None if i == 0 else bool(lb["feasible"]), **r})
        feas = [r for r in rows[1:] if r["feasible"]]
        res["settings"][name] = dict(zip(("estimator", "sideslip", "mu_mode", "planner",
                                          "noise_case"), SETTINGS[name]))
        res["summary"][name] = {"paper": rows[0],
                                "random_feasible": _summary(feas) if feas else None}
        res["runs"][name] = rows
        s = res["summary"][name]["random_feasible"]
        print(f"{name:20s} paper " + ("non-finite" if rows[0].get("nonfinite") else
                                      f"{rows[0]['max_departure_m']:.2f} m")
              + (f"; {s['scenes']} feasible scenes: on road, no collision "
                 f"{s['on_road_no_collision']:.3f}, median {s['median_max_departure_m']:.2f} m"
                 if s else "") + f"  ({time.perf_counter() - t1:.0f} s)", flush=True)
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    with open(os.path.join(a.out, "estimator-options.json"), "w") as f:
        json.dump(res, f, indent=1, default=float)
    with open(os.path.join(a.out, "estimator-options.md"), "w") as f:
        f.write(markdown(res))
    print(f"-> {os.path.join(a.out, 'estimator-options.md')}")


if __name__ == "__main__":
    main()
