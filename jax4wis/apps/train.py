"""``jax4wis train``: train the LSTM tire-force estimator.

    jax4wis train --data data/train --out runs/lstm             # CPU-sized defaults
    jax4wis train --data data/train --out runs/paper --paper    # Table II values
    jax4wis train --data data/train --out runs/lstm             # again: resumes

Bad input: one line on stderr, exit code 2. A non-finite loss: exit code 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

HELP = """Train the LSTM tire-force estimator (paper Section II-A) on a data set made by
`jax4wis generate`. Inputs are the paper's five IMU signals unless --inputs says otherwise;
targets are the eight tire forces (Fx, Fy per wheel) in newtons. Training follows MATLAB
trainNetwork semantics for the paper's eight hyperparameters (Adam; global-norm gradient
clipping; learning rate x drop factor every drop period epochs; validation every N
iterations; sequences cut into chunks of the sequence length; best-validation weights kept).
The sample rate is the data set's; the estimator must later run at that rate. The run
folder gets metrics.jsonl (one line per validation), best/ (the best-validation estimator,
for jax4wis.lstm.load), state/ (checkpoint at every validation), learning_curves.png,
summary.json and eval_val.json (per-wheel RMSE on the validation scenarios).
Running the same command again resumes an interrupted run (a finished one is left as is)."""


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise _UsageError(message)


def _parser(prog):
    p = _Parser(prog=prog, description=HELP,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, metavar="DIR", help="data set folder")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder (created or resumed)")
    p.add_argument("--paper", action="store_true",
                   help="start from Table II's optimal hyperparameters (508 epochs, ...; "
                   "sequence length 6553 samples at 1 kHz, scaled to the data's rate)")
    p.add_argument("--epochs", type=int, help="maximum epochs")
    p.add_argument("--validation-frequency", type=int, help="[iterations] between validations")
    p.add_argument("--gradient-threshold", type=float, help="global L2-norm gradient clip")
    p.add_argument("--lr", type=float, help="initial learning rate")
    p.add_argument("--drop-period", type=int, help="[epochs] between learning-rate drops")
    p.add_argument("--drop-factor", type=float, help="learning-rate drop factor, in (0, 1]")
    p.add_argument("--batch", type=int, help="mini-batch size [sequences]")
    p.add_argument("--sequence-length", type=int, help="[samples] training chunk length")
    p.add_argument("--hidden", type=int, help="LSTM units per layer (default 64)")
    p.add_argument("--layers", type=int, help="stacked LSTM layers (default 2)")
    p.add_argument("--inputs", help="comma-separated input channels (default the five IMU "
                   "signals roll_rate,pitch_rate,yaw_rate,roll,yaw)")
    p.add_argument("--seed", type=int, help="seed (init, split, shuffling; default 0)")
    p.add_argument("--val-fraction", type=float, help="validation share of scenarios (0.2)")
    p.add_argument("--input-noise", type=int, metavar="CASE",
                   help="Table VI noise case (1 or 2) added to the training inputs, a fresh "
                   "draw each iteration (default 0: clean; validation stays clean)")
    p.add_argument("--max-seconds", type=float, help="stop (resumable) after this long [s]")
    p.add_argument("--restart", action="store_true",
                   help="start over instead of resuming what --out holds")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--host-devices", type=int, default=None, metavar="N",
                   help="split the CPU into N XLA devices and train data-parallel over "
                   "them (default: one per core; 1: off; ignored if XLA_FLAGS sets a count)")
    return p


def _config(a, rate_hz):
    from jax4wis import lstm, training

    net = {"rate_hz": rate_hz}
    for k in ("hidden", "layers"):
        if getattr(a, k) is not None:
            net[k] = getattr(a, k)
    if a.inputs is not None:
        net["input_channels"] = tuple(c.strip() for c in a.inputs.split(",") if c.strip())
    net = lstm.LSTMConfig(**net)
    cfg = training.TrainConfig.paper(rate_hz, lstm=net) if a.paper else training.TrainConfig(
        lstm=net)
    over = {"max_epochs": a.epochs, "validation_frequency": a.validation_frequency,
            "gradient_threshold": a.gradient_threshold, "initial_learning_rate": a.lr,
            "drop_period": a.drop_period, "drop_factor": a.drop_factor,
            "mini_batch_size": a.batch, "sequence_length": a.sequence_length, "seed": a.seed,
            "val_fraction": a.val_fraction, "input_noise_case": a.input_noise}
    return dataclasses.replace(cfg, **{k: v for k, v in over.items() if v is not None})


def main(argv=None, prog="jax4wis train"):
    try:
        a = _parser(prog).parse_args(argv)
        from jax4wis import hostcpu
        hostcpu.request(a.host_devices)  # before JAX's first computation; ValueError: exit 2
        from jax4wis import datagen, lstm, rundir, training

        try:  # the whole data set is checked before anything is written to --out
            meta = datagen.check_data_set(a.data)
        except datagen.DataError as e:
            raise _UsageError(f"--data {a.data}: {e}") from None
        cfg = _config(a, float(meta["rate_hz"]))
        rundir.open_run_folder(a.out, "train", inputs=[("--data", a.data)],
                               legacy=("train_config.json",))
        try:
            summary = training.train(a.data, a.out, cfg, resume=not a.restart,
                                     progress=not a.no_progress, max_seconds=a.max_seconds)
        except training.ResumeError as e:
            raise _UsageError(f"{e.reason}; use another --out, or --restart to start "
                              "over") from None
        if summary["finished"]:
            est, _ = lstm.load(os.path.join(a.out, "best"))
            with open(os.path.join(a.out, "split.json")) as f:
                val = json.load(f)["val"]
            ev = training.evaluate(est, a.data, val)
            rundir.write_json(os.path.join(a.out, "eval_val.json"), ev)
            summary["val_rmse_fx_N"] = ev.get("rmse_fx_N")
            summary["val_rmse_fy_N"] = ev.get("rmse_fy_N")
        print(json.dumps(summary, indent=1))
        return 0
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; run the same command again to resume",
              file=sys.stderr)
        return 130
    except RuntimeError as e:  # training.TrainingDiverged
        print(f"{prog}: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 (one line, not a traceback, for the user)
        from jax4wis.apps.cli import error_line

        line = str(e) if isinstance(e, _UsageError) else error_line(e)
        if line is None:
            if os.environ.get("JAX4WIS_TRACEBACK"):
                raise
            line = f"internal error: {type(e).__name__}: {e} (JAX4WIS_TRACEBACK=1 shows where)"
            print(f"{prog}: {line.splitlines()[0]}", file=sys.stderr)
            return 1
        print(f"{prog}: error: {line.splitlines()[0]}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
