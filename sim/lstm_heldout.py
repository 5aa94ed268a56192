"""The LSTMs of several ``jax4wis reproduce`` output folders, compared on held-out scenes.

``reproduce`` reports its networks on the paper scene and on its sweep (stream 7 of
``scenarios.SWEEP``). To choose between training set-ups (``--training-data``,
``--inputs``) without choosing on the scenes that are then reported, this runs every
network of each folder (``lstm-run``, ``lstm-run-1``, ...) in reproduce's loop (4wisd-dyc,
the default MPC, side-slip observer, case-1 noise unless ``--noise-case``) on
``--scenes`` scenes of the same distribution drawn from another stream (13, as
``sim/estimator_options.py``), and gives per folder the median and range over its
networks of: the on-the-road-and-no-collision rate over the feasible scenes
(``feasibility.label``), and, over those scenes, the median max departure, max side-slip
error and mean and worst-wheel Fy and Fx RMSE.

    python sim/lstm_heldout.py --runs study=runs/reproduce random=runs/reproduce-random \\
        --out docs/figures          # lstm-heldout-case1.json and .md
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time


#: the random stream of the held-out scenes (reproduce's sweep uses 7)
STREAM = 13


def networks(folder):
    """The trained networks of a reproduce output folder, in seed order: [(name, path)]."""
    runs = sorted(glob.glob(os.path.join(folder, "lstm-run*")),
                  key=lambda p: (len(os.path.basename(p)), os.path.basename(p)))
    found = [(os.path.basename(r), os.path.join(r, "best")) for r in runs
             if os.path.isdir(os.path.join(r, "best"))]
    if not found:
        raise FileNotFoundError(f"{folder}: no lstm-run*/best network (a reproduce output "
                                "folder made without --pretrained)")
    return found


def network_summary(ms, feasible):
    """One network's numbers over the feasible scenes (``metrics.summarize``: a run that
    went non-finite counts as off the road)."""
    from jax4wis import metrics

    s = metrics.summarize(m for m, ok in zip(ms, feasible) if ok)
    return {"scenes": s["runs"], "failed_runs": s["nonfinite_runs"],
            "on_road_no_collision": s["on_road_no_collision_rate"],
            **{k: s[k] for k in KEYS[1:]}}


KEYS = ("on_road_no_collision", "median_max_departure_m", "median_max_beta_error_deg",
        "median_mean_fy_rmse_N", "median_worst_fy_rmse_N", "median_worst_fx_rmse_N")


def over_networks(per_net):
    """Median and [min, max] over a folder's networks of each number (``reproduce.spread``,
    as the report's over-seeds numbers)."""
    from jax4wis.apps.reproduce import spread

    out = {}
    for k in KEYS:
        s = spread(p[k] for p in per_net)
        out[k] = {"median": s["median"], "range": [s["min"], s["max"]]} if s else None
    return out


def markdown(res) -> str:
    heads = ("on road, no collision", "max departure [m]", "max side-slip error [deg]",
             "mean Fy RMSE [N]", "worst-wheel Fy RMSE [N]", "worst-wheel Fx RMSE [N]")
    nd = (3, 2, 2, 0, 0, 0)
    lines = ["| run | networks | " + " | ".join(heads) + " |",
             "| --- | ---: | " + " | ".join("---:" for _ in heads) + " |"]
    for label, r in res["runs"].items():
        cells = []
        for k, d in zip(KEYS, nd):
            s = r["over_networks"][k]
            cells.append("n/a" if s is None else
                         f"{s['median']:.{d}f} [{s['range'][0]:.{d}f}-{s['range'][1]:.{d}f}]")
        lines.append(f"| {label} | {len(r['networks'])} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0] + " Medians over scenes, then median and "
        "range over each folder's networks.")
    ap.add_argument("--runs", nargs="+", required=True, metavar="LABEL=DIR",
                    help="reproduce output folders, each with a label for the table")
    ap.add_argument("--scenes", type=int, default=64,
                    help="held-out scenes of scenarios.SWEEP (default 64)")
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated time (default 10)")
    ap.add_argument("--noise-case", type=int, default=1, choices=(0, 1),
                    help="sensor noise of Table VI (default 1, as the sweep)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the held-out scenes")
    ap.add_argument("--out", default=None,
                    help="folder for lstm-heldout-caseN.json and .md (N: --noise-case)")
    a = ap.parse_args(argv)
    runs, folders = {}, {}
    for item in a.runs:
        label, sep, folder = item.partition("=")
        if not sep or not label or not folder:
            ap.error(f"--runs: LABEL=DIR, got {item!r}")
        try:
            runs[label], folders[label] = networks(folder), folder
        except FileNotFoundError as err:
            ap.error(str(err))
    if a.scenes < 1 or not a.seconds > 0:
        ap.error("--scenes must be >= 1 and --seconds > 0")

    from jax4wis import lstm, scenarios
    from jax4wis.apps import reproduce

    specs = scenarios.sample(scenarios.SWEEP, a.scenes, a.seed, STREAM)
    noisy = a.noise_case == 1
    scens = [reproduce._scenario(sp, 1.0 if noisy else 0.0) for sp in specs]
    feasible = [lb["feasible"] for lb in reproduce.sweep_labels(specs)]
    n = int(round(a.seconds / reproduce.CONTROL_DT))
    res = {"command": " ".join(["python sim/lstm_heldout.py",
                                *(sys.argv[1:] if argv is None else argv)]),
           "scenes": a.scenes, "stream": STREAM, "seed": a.seed, "seconds": a.seconds,
           "noise_case": a.noise_case, "feasible_scenes": int(sum(feasible)), "runs": {}}
    t0 = time.perf_counter()
    for label, nets in runs.items():
        per_net = []
        for name, path in nets:
            est = lstm.load(path)[0]
            lg = reproduce.run_batch("4wisd-dyc", "lstm", scens, n, noisy, est)
            ms = [reproduce._metrics(reproduce._take(lg, i), scens[i], a.seconds)
                  for i in range(len(scens))]
            per_net.append({"network": name, **network_summary(ms, feasible)})
            print(f"{label}/{name}: {time.perf_counter() - t0:.0f} s", flush=True)
        res["runs"][label] = {"folder": folders[label], "networks": per_net,
                              "over_networks": over_networks(per_net)}
    table = markdown(res)
    print(table)
    if a.out:
        os.makedirs(a.out, exist_ok=True)
        name = os.path.join(a.out, f"lstm-heldout-case{a.noise_case}")
        with open(name + ".json", "w") as f:
            json.dump(res, f, indent=1)
        with open(name + ".md", "w") as f:
            f.write(table)
    return res


if __name__ == "__main__":
    main()
