"""The APF planner's two safety rules on tuning scenes: the latest-pass share and the
road-edge look-ahead (``apf.Scene.pass_share``, ``apf.Scene.edge_look_s``).

Runs reproduce's loop (``--controller``, oracle forces, no noise) on two tuning families
that the reported results do not use, for each setting SHARE/LOOK (SHARE ``off``
switches the latest-pass rule off; ``off/1`` is, up to the finer sampling of the friction
ahead, the planner before the two rules):

- random: ``--random`` scenes of the sweep's ranges (``scenarios.SWEEP``) from stream 17
  (reproduce's sweep uses 7), summarised over the feasible ones (``feasibility.label``);
- paper-like: ``--paper-like`` variations of the paper's scene (70-90 km/h, obstacle at
  50-70 m, a 0.15-0.3 patch 30-50 m long starting at 35-55 m; NumPy seed 23).

Per family and setting: the on-road-and-no-collision, collision and left-road rates and
the median and 90th percentile of the max departure (``metrics.summarize``).

    python sim/planner_rules.py --out docs/figures/planner-rules   # planner-rules.json, .md
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

#: random stream of the random tuning family (reproduce's sweep uses 7, held-out LSTM
#: scenes 13)
STREAM = 17
#: NumPy seed of the paper-like family
PAPER_LIKE_SEED = 23
SETTINGS = ("off/1", "off/2", "0.05/2", "0.1/2", "0.2/2", "0.3/2", "0.5/2", "0.1/3", "0.1/4")


def parse_setting(text):
    """'SHARE/LOOK' -> (pass_share, edge_look_s); SHARE 'off' is inf (the rule off)."""
    share, sep, look = text.partition("/")
    if not sep:
        raise ValueError(f"a setting is SHARE/LOOK (e.g. 0.1/2 or off/1), got {text!r}")
    s = math.inf if share == "off" else float(share)
    t = float(look)
    if not (s > 0 and math.isfinite(t) and t > 0):
        raise ValueError(f"{text!r}: SHARE must be > 0 (or off) and LOOK a number of s > 0")
    return s, t


def paper_like(n, seed=PAPER_LIKE_SEED):
    """``n`` specs near the paper's scene (module docstring), as dicts."""
    import numpy as np

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        kmh, obs, x0 = rng.uniform(70, 90), rng.uniform(50, 70), rng.uniform(35, 55)
        length, mu = rng.uniform(30, 50), rng.uniform(0.15, 0.3)
        out.append({"speed_kmh": float(kmh), "obstacle_x_m": float(obs), "patch_x0_m": float(x0),
                    "patch_x1_m": float(x0 + length), "mu_low": float(mu)})
    return out


def _num(v):
    return "n/a" if v is None else f"{v:.3f}"


def markdown(res):
    rows = ["| setting (share / look s) | family | scenes | on road, no collision | collision "
            "| left road | median max departure [m] | p90 [m] |",
            "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, fams in res["summary"].items():
        for fam, s in fams.items():
            rows.append(f"| {name} | {fam} | {s['runs']} | "
                        + " | ".join(_num(s[k]) for k in (
                            "on_road_no_collision_rate", "collision_rate", "left_road_rate",
                            "median_max_departure_m", "p90_max_departure_m")) + " |")
    return "\n".join(rows) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), metavar="SHARE/LOOK",
                    help="latest-pass share (or off) / edge look-ahead [s] (default: "
                    + " ".join(SETTINGS) + ")")
    ap.add_argument("--random", type=int, default=128,
                    help="random scenes of the sweep's ranges, stream 17 (default 128)")
    ap.add_argument("--paper-like", type=int, default=48,
                    help="variations of the paper's scene (default 48)")
    ap.add_argument("--controller", default="4wisd-dyc", choices=("4wisd-dyc", "4wis", "fws"))
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated time (default 10)")
    ap.add_argument("--out", default=None, help="folder for planner-rules.json and .md")
    a = ap.parse_args(argv)
    try:
        settings = {s: parse_setting(s) for s in a.settings}
    except ValueError as err:
        ap.error(str(err))
    if len(settings) < len(a.settings):
        ap.error("--settings: a setting is given twice")
    if a.random < 0 or a.paper_like < 0 or a.random + a.paper_like < 1:
        ap.error("--random and --paper-like must be >= 0, at least one scene in all")
    if not (math.isfinite(a.seconds) and a.seconds > 0):
        ap.error("--seconds must be a number > 0")

    import jax.numpy as jnp

    from jax4wis import metrics, scenarios
    from jax4wis.apps import reproduce

    specs = scenarios.sample(scenarios.SWEEP, a.random, 0, STREAM)
    feasible = [lb["feasible"] for lb in reproduce.sweep_labels(specs)]
    like = paper_like(a.paper_like)
    # both families as reproduce's sweep builds its scenes (a paper-like spec has no
    # noise seed and a full-width patch)
    base = [reproduce._scenario(sp, 0.0) for sp in specs + like]
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    n = int(round(a.seconds / reproduce.CONTROL_DT))
    if n < 1:
        ap.error(f"--seconds: at least one control period ({reproduce.CONTROL_DT} s)")
    res = {"command": " ".join(["python sim/planner_rules.py",
                                *(sys.argv[1:] if argv is None else argv)]),
           "controller": a.controller, "estimator": "oracle", "seconds": a.seconds,
           "random": {"scenes": a.random, "stream": STREAM, "feasible": int(sum(feasible))},
           "paper_like": {"scenes": a.paper_like, "seed": PAPER_LIKE_SEED, "specs": like},
           "summary": {}, "failures": {}}
    t0 = time.perf_counter()
    for name, (share, look) in settings.items():
        scens = [s.replace(scene=s.scene.replace(pass_share=f32(share), edge_look_s=f32(look)))
                 for s in base]
        lg = reproduce.run_batch(a.controller, "oracle", scens, n, False, None,
                                 progress=sys.stderr.isatty())
        ms = [reproduce._metrics(reproduce._take(lg, i), scens[i], a.seconds)
              for i in range(len(scens))]
        rnd, pl = ms[:a.random], ms[a.random:]
        fams = {}
        if a.random:
            fams["random (feasible)"] = metrics.summarize(
                m for m, ok in zip(rnd, feasible) if ok)
        if a.paper_like:
            fams["paper-like"] = metrics.summarize(pl)
        res["summary"][name] = fams
        res["failures"][name] = [
            {"family": "random" if i < a.random else "paper-like",
             "spec": (specs + like)[i], "collision": bool(m and m["collision"]),
             "left_road": bool(m is None or m["left_road"])}
            for i, m in enumerate(ms)
            if (i >= a.random or feasible[i]) and (m is None or m["collision"] or m["left_road"])]
        print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
    if a.out:   # the numbers first: a failing table never loses the run
        os.makedirs(a.out, exist_ok=True)
        with open(os.path.join(a.out, "planner-rules.json"), "w") as f:
            json.dump(res, f, indent=1)
    table = markdown(res)
    print(table)
    if a.out:
        with open(os.path.join(a.out, "planner-rules.md"), "w") as f:
            f.write(table)
    return res


if __name__ == "__main__":
    main()
