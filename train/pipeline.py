"""Closed-loop data -> LSTM tire-force estimator -> per-wheel RMSE against the EKF.

1. ``loopdata.generate``: closed-loop runs (oracle forces) over random paper-like scenes,
   into OUT/data (training and validation) and OUT/held-out (another seed);
2. ``training.train``: the LSTM on OUT/data, into OUT/run (MATLAB trainNetwork
   semantics, best-validation weights in OUT/run/best);
3. ``training.evaluate`` and ``evaluation.evaluate_ekf``: per-wheel RMSE of the forces
   (eq. 57) of the trained LSTM and of the EKF over the whole held-out records.

Writes OUT/pipeline.json (the configuration, the training summary and both RMSE tables)
and OUT/pipeline.png. Rerunning with the same arguments reuses the data folders and
resumes the training from its last checkpoint (a finished run is not trained again);
other data or training arguments need another --out.
A starting point: edit the data, the network or the estimators compared here.

    python train/pipeline.py --out runs/pipeline                        # ~1-2 min on a CPU
    python train/pipeline.py --out runs/pipeline                        # again: resumes
    python train/pipeline.py --scenarios 256 --seconds 10 --epochs 100 \
        --sequence-length 500 --out runs/big                            # larger
"""

from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np

from jax4wis import closed_loop, ekf, evaluation, loopdata, lstm, rundir, training
from jax4wis.params import WHEELS, VehicleParams

#: the held-out set's seed is the training seed plus this (another stream of scenes)
HELD_OUT_SEED_OFFSET = 1000


def data_set(path, n, seconds, seed, controllers, chunk):
    """The closed-loop data set in ``path``: made if absent, reused if it was made with
    these settings (anything else there is refused, never overwritten)."""
    want = {"scenarios_requested": n, "seconds": float(seconds), "seed": seed,
            "controllers": list(controllers)}
    meta_path = os.path.join(path, "metadata.json")
    if os.path.isfile(meta_path):
        with open(meta_path) as f:
            meta = json.load(f)
        have = {k: meta.get(k) for k in want}
        if have != want:
            raise ValueError(f"{path} holds another data set ({have}, asked {want}); "
                             "use another --out")
        print(f"data: reusing {path}")
        return meta
    # atomic: an interrupted generation leaves no half-written folder to reuse
    with rundir.atomic_folder(path, overwrite=False) as tmp:
        return loopdata.generate(tmp, n, seconds, seed, controllers=controllers, chunk=chunk,
                                 progress=True)


def rmse_rows(results):
    """Printable per-wheel table, one row per estimator and force."""
    lines = [f"{'':14}" + "".join(f"{w:>9}" for w in WHEELS)]
    for name, r in results.items():
        for kind in ("fx", "fy"):
            lines.append(f"{name + ' ' + kind + ' [N]':14}"
                         + "".join(f"{r[f'rmse_{kind}_N'][w]:9.1f}" for w in WHEELS))
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split(
        "\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/pipeline", help="folder for data, run and results")
    g = ap.add_argument_group("data")
    g.add_argument("--scenarios", type=int, default=64,
                   help="closed-loop runs for training and validation (default 64)")
    g.add_argument("--held-out", type=int, default=12,
                   help="closed-loop runs of the held-out set (default 12)")
    g.add_argument("--seconds", type=float, default=5.0, help="length of each run [s]")
    g.add_argument("--controllers", default=",".join(closed_loop.CONTROLLERS),
                   help="controllers driving the runs, cycled chunk by chunk "
                        "(default: all, %(default)s)")
    g.add_argument("--seed", type=int, default=0,
                   help=f"data, weights and split seed; the held-out set's is "
                        f"seed + {HELD_OUT_SEED_OFFSET}")
    g = ap.add_argument_group("training (TrainConfig)")
    g.add_argument("--epochs", type=int, default=40, help="max_epochs (default 40)")
    g.add_argument("--drop-period", type=int, default=15,
                   help="epochs between halvings of the learning rate (default 15)")
    g.add_argument("--sequence-length", type=int, default=100,
                   help="window length [samples at 100 Hz] (default 100)")
    g.add_argument("--batch", type=int, default=16, help="mini_batch_size (default 16)")
    g.add_argument("--hidden", type=int, default=32, help="LSTM units per layer (default 32)")
    g.add_argument("--lr", type=float, default=0.005, help="initial learning rate")
    g = ap.add_argument_group("evaluation")
    g.add_argument("--noise-case", type=int, choices=(0, 1, 2), default=0,
                   help="sensor noise added to the estimators' inputs: 0 none, 1 or 2 the "
                        "paper's Tables V (EKF) and VI (LSTM)")
    g.add_argument("--ekf-covariance", choices=("paper", "matched"), default="paper",
                   help="EKF covariances: the paper's or matched to the sensors "
                        "(ekf.EKFConfig.matched)")
    a = ap.parse_args(argv)
    controllers = tuple(c.strip() for c in a.controllers.split(",") if c.strip())
    if not controllers or any(c not in closed_loop.CONTROLLERS for c in controllers):
        ap.error(f"--controllers: from {','.join(closed_loop.CONTROLLERS)}")
    if a.scenarios < 2 or a.held_out < 1 or not a.seconds > 0:
        ap.error("need --scenarios >= 2 (training + validation), --held-out >= 1, "
                 "--seconds > 0")
    if a.sequence_length > round(a.seconds * loopdata.RATE_HZ):
        ap.error(f"--sequence-length {a.sequence_length} is longer than a run "
                 f"({a.seconds:g} s at {loopdata.RATE_HZ:g} Hz)")
    try:
        cfg = training.TrainConfig(max_epochs=a.epochs, sequence_length=a.sequence_length,
                                   mini_batch_size=a.batch, initial_learning_rate=a.lr,
                                   drop_period=a.drop_period,
                                   lstm=lstm.LSTMConfig(hidden=a.hidden), seed=a.seed)
    except ValueError as e:
        ap.error(str(e))
    os.makedirs(a.out, exist_ok=True)

    # one chunk size for both sets, no larger than either: each controller's loop is then
    # compiled once (for that batch shape) and serves both
    chunk = max(1, math.ceil(min(a.scenarios, a.held_out) / len(controllers)))
    data_dir, test_dir = os.path.join(a.out, "data"), os.path.join(a.out, "held-out")
    run_dir = os.path.join(a.out, "run")
    try:
        meta = data_set(data_dir, a.scenarios, a.seconds, a.seed, controllers, chunk)
        test_meta = data_set(test_dir, a.held_out, a.seconds, a.seed + HELD_OUT_SEED_OFFSET,
                             controllers, chunk)
        # resume=True: continue the run in run_dir from its last checkpoint (refused if
        # it was started with another TrainConfig or data set)
        summary = training.train(data_dir, run_dir, cfg, resume=True, progress=True)
    except ValueError as e:
        ap.error(str(e))
    est, _ = lstm.load(os.path.join(run_dir, "best"))

    ekf_cfg = ekf.EKFConfig() if a.ekf_covariance == "paper" else ekf.EKFConfig.matched()
    results = {
        "lstm": training.evaluate(est, test_dir, noise_case=a.noise_case, seed=a.seed),
        "ekf": evaluation.evaluate_ekf(VehicleParams(), ekf_cfg, test_dir,
                                       noise_case=a.noise_case, seed=a.seed)}
    results = {k: {f: v[f] for f in ("rmse_fx_N", "rmse_fy_N", "scenarios", "samples")}
               for k, v in results.items()}
    print(f"per-wheel RMSE on {test_meta['scenarios_written']} held-out runs of "
          f"{a.seconds:g} s (noise case {a.noise_case}):\n{rmse_rows(results)}")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    x = np.arange(len(WHEELS))
    for ax, kind in zip(axes, ("fx", "fy")):
        for k, (name, r) in enumerate(results.items()):
            ax.bar(x + 0.4 * (k - 0.5), [r[f"rmse_{kind}_N"][w] for w in WHEELS], 0.4,
                   label=name)
        ax.set(xticks=x, xticklabels=WHEELS, ylabel=f"RMSE of {kind} [N]",
               title=f"{kind}, held-out closed-loop runs")
        ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(a.out, "pipeline.png"), dpi=110)
    plt.close(fig)
    out = {"config": {"args": vars(a), "train_config": cfg.to_json(), "chunk": chunk,
                      "data": {k: meta[k] for k in ("seed", "scenarios_written", "seconds")},
                      "held_out": {k: test_meta[k] for k in ("seed", "scenarios_written",
                                                             "seconds")}},
           "training": summary, "rmse": results}
    rundir.write_json(os.path.join(a.out, "pipeline.json"), out)
    print(f"-> {a.out}/pipeline.json, pipeline.png; learning curves in {run_dir}")
    return out


if __name__ == "__main__":
    main()
