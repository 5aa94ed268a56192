"""``jax4wis`` command line: open-loop manoeuvres and batched data generation.

Every command validates its arguments before any work, prints one line and exits
with code 2 on bad input, and writes its output folder atomically (into a
temporary sibling, renamed at the end), so a failed run never leaves half a result.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import sys
import time
import warnings

from jax4wis import manoeuvres, rundir, units
from jax4wis.params import MU_NOMINAL

#: the random stream of ``simulate --scenarios`` (``scenarios.sample``)
SIMULATE_STREAM = 3


class UsageError(Exception):
    """Bad input: reported as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of usage + message
        raise UsageError(f"{self.prog}: {message}")


def _number(kind, what, ok, rule):
    """An argparse type: ``kind`` (float or int) of ``what`` passing ``ok``, else ``rule``."""
    def parse(s):
        try:
            v = kind(s)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{what} must be {'an integer' if kind is int else 'a number'}, got {s!r}"
            ) from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"{what} must be {rule}, got {s}")
        return v
    return parse


def _positive(what):
    return _number(float, what, lambda v: 0 < v < float("inf"), "> 0")


#: physical ranges of the command line's speeds and durations
MAX_SPEED_KMH = 250.0
MAX_SECONDS = 3600.0


def _speed(s):
    return _number(float, "speed", lambda v: 0 < v <= MAX_SPEED_KMH,
                   f"in (0, {MAX_SPEED_KMH:g}] km/h")(s)


def _duration(what="duration"):
    return _number(float, what, lambda v: 0 < v <= MAX_SECONDS, f"in (0, {MAX_SECONDS:g}] s")


#: seeds are 32-bit (JAX's and NumPy's keys)
_seed = _number(int, "seed", lambda v: 0 <= v < 2**32, "in [0, 2^32)")
_friction = _number(float, "friction", lambda v: 0.0 < v <= 1.5, "in (0, 1.5]")
_finite = _number(float, "value", lambda v: abs(v) < float("inf"), "finite")
_count = _number(int, "count", lambda v: v >= 1, ">= 1")


def _manoeuvre(s):
    if s not in manoeuvres.NAMES:
        raise argparse.ArgumentTypeError(
            f"unknown manoeuvre {s!r}; valid: {', '.join(manoeuvres.NAMES)}")
    return s


def _patch(s):
    try:
        mu, x0, x1 = (float(v) for v in s.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--patch wants MU,X0,X1, got {s!r}") from None
    if not 0.0 < mu <= 1.5:
        raise argparse.ArgumentTypeError(f"patch friction must be in (0, 1.5], got {mu}")
    if not x1 > x0:
        raise argparse.ArgumentTypeError(f"patch end X1 must be beyond start X0, got {s!r}")
    return mu, x0, x1


def _output_args(parser, sized=True):
    parser.add_argument("--out", required=True, help="output folder (created; must be absent "
                        "or empty)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an output folder that jax4wis wrote (never the current "
                        "folder, a folder holding it, or an input of the command)")
    if sized:
        parser.add_argument("--no-size-check", action="store_true",
                            help="go on even if the estimated memory or disk need exceeds "
                            "what is free")


def _free_memory():
    """[bytes] memory available (Linux /proc/meminfo), or None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return None


def _free_disk(path):
    """[bytes] free on the filesystem that would hold ``path``."""
    p = os.path.abspath(path)
    while not os.path.exists(p):
        p = os.path.dirname(p)
    return shutil.disk_usage(p).free


def _gb(n):
    return f"{n / 1e9:.3g} GB"


def _check_size(a, what, disk=0.0, memory=0.0):
    """Refuse a job whose estimated disk or memory need exceeds what is free (one line
    with the estimate; ``--no-size-check`` goes on)."""
    if getattr(a, "no_size_check", False):
        return
    free_d, free_m = _free_disk(a.out), _free_memory()
    if disk > free_d:
        raise UsageError(f"{what} needs about {_gb(disk)} of disk under {a.out}, {_gb(free_d)} "
                         "free; make it smaller or pass --no-size-check")
    if free_m is not None and memory > free_m:
        raise UsageError(f"{what} needs about {_gb(memory)} of memory, {_gb(free_m)} "
                         "available; make it smaller or pass --no-size-check")


#: floats per control step of a closed-loop Log (closed_loop.Log's fields) and of the
#: data sets' four groups (sensors.GROUPS); a factor for the copies a run holds at once
_LOG_FLOATS, _DATA_FLOATS, _COPIES = 60, 45, 4


def _build_parser():
    p = _Parser(prog="jax4wis", description=(
        "jax4wis: batched, differentiable 4WISD vehicle simulation in JAX. "
        "Units on the command line are the ones in the flag names (km/h, deg, s, Hz); "
        "everything inside is SI."))
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    o = sub.add_parser("open-loop", help="run one open-loop manoeuvre on the truth plant",
                       description="Run one open-loop manoeuvre (per-wheel steer and torque "
                       "commands) on the truth plant; write the trajectory (trajectory.npz), "
                       "PNG plots and the configuration (config.json).")
    o.add_argument("--manoeuvre", type=_manoeuvre, required=True,
                   help=f"one of: {', '.join(manoeuvres.NAMES)}")
    o.add_argument("--speed-kmh", type=_speed, default=80.0,
                   help="initial speed [km/h] (default 80)")
    o.add_argument("--mu", type=_friction, default=MU_NOMINAL,
                   help=f"road friction (default {MU_NOMINAL:g})")
    o.add_argument("--patch", type=_patch, default=None, metavar="MU,X0,X1",
                   help="a full-width friction patch MU from X0 to X1 [m], e.g. 0.2,60,120")
    o.add_argument("--seconds", type=_duration(), default=10.0,
                   help="duration [s] (default 10)")
    o.add_argument("--amplitude-deg", type=_finite, default=None,
                   help="front road-wheel steer amplitude [deg] (default per manoeuvre: "
                   + ", ".join(f"{k} {v[0]}" for k, v in manoeuvres.DEFAULTS.items()) + ")")
    o.add_argument("--period-s", type=_positive("period"), default=None,
                   help="manoeuvre period [s] (default per manoeuvre)")
    o.add_argument("--start-s", type=_finite, default=1.0, help="manoeuvre start [s] (default 1)")
    o.add_argument("--rear-ratio", type=_finite, default=0.0,
                   help="rear steer as a fraction of front steer (default 0: front steering)")
    o.add_argument("--torque-amp", type=_finite, default=0.0,
                   help="per-wheel random multisine torque amplitude [N m] (default 0)")
    o.add_argument("--seed", type=_seed, default=0, help="seed of the random multisines")
    _output_args(o)

    g = sub.add_parser("generate", help="generate a batched training data set",
                       description="Run a large batch of varied open-loop rollouts (speeds "
                       "40-120 km/h, friction patches 0.1-1.0 at random places, all "
                       "manoeuvres at random amplitudes) in one compiled program, and write "
                       "shards of sensor signals, inputs and true tire forces with "
                       "metadata.json. Same seed, same bytes.")
    g.add_argument("--scenarios", type=_count, required=True, help="number of scenarios")
    g.add_argument("--seconds", type=_duration(), required=True,
                   help="duration of each scenario [s]")
    g.add_argument("--rate-hz", type=_positive("rate"), default=None,
                   help="sample rate of the data [Hz]; must divide the plant's 1000 Hz "
                   "(default 1000; closed-loop data: the control rate, 100)")
    g.add_argument("--source", choices=("open-loop", "closed-loop"), default="open-loop",
                   help="open-loop: random manoeuvres (default); closed-loop: the MPC + DYC "
                   "loop with oracle forces over random paper-like scenes (patch mu "
                   "0.1-0.85, 60-100 km/h, obstacle 40-100 m, MPC weights between tuned and "
                   "paper; controllers fws, 4wis, 4wisd-dyc in turn), the data an estimator "
                   "meets inside the loop")
    g.add_argument("--seed", type=_seed, default=0, help="root seed (default 0)")
    g.add_argument("--chunk", type=_count, default=128,
                   help="scenarios per compiled call and per shard (default 128); bounds memory")
    _output_args(g)
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    c = sub.add_parser("simulate", help="closed-loop path tracking (APF + MPC + DYC)",
                       description="Closed-loop obstacle avoidance over a low-friction patch: "
                       "APF reference, LTV-MPC steering (batched ADMM QP), sliding-mode DYC torque "
                       "vectoring and a speed PI, on the truth plant. Writes results.json "
                       "(metrics with units in the key names, and the configuration) and PNG "
                       "figures. With --scenarios N, a batch of random scenarios in one "
                       "compiled, vmapped program.")
    c.add_argument("--controller", choices=("fws", "4wis", "4wisd-dyc"), default="4wisd-dyc")
    c.add_argument("--estimator", choices=("oracle", "none", "ekf", "ekf-mf", "lstm"),
                   default="oracle",
                   help="tire-force source: oracle (the plant's true forces), none (linear-tire "
                   "guess), ekf (the paper's 15-state EKF on 9 measurements, linear tire), "
                   "ekf-mf (the same filter with a Magic Formula tire at the friction of "
                   "--mu-mode), lstm (network on the IMU signals; --lstm)")
    c.add_argument("--lstm", default=None, metavar="DIR",
                   help="trained LSTM folder (from `jax4wis train`, its best/ folder or the "
                   "run folder); default: the weights shipped in the package")
    c.add_argument("--noise-case", type=int, choices=(0, 1, 2), default=0,
                   help="sensor noise on the estimators' inputs: 0 none, 1 or 2 as Tables V "
                   "(EKF) and VI (LSTM); seeded per scenario from --seed")
    c.add_argument("--ekf-covariance", choices=("paper", "matched"), default="paper",
                   help="EKF noise covariances: paper (as printed) or matched (R = Table V "
                   "case-1 variances, (100 N)^2 per step on the forces)")
    c.add_argument("--weights", choices=("paper", "tuned"), default="paper",
                   help="MPC weights: paper (Q=1, R=1000, plus a toe penalty, with a 0.05 s "
                   "prediction step; the default, as reproduce's) or tuned (Q=50, R=1 at a "
                   "0.01 s prediction step, the earlier default: aggressive)")

    c.add_argument("--mu-mode", choices=("nominal", "estimated", "oracle"), default="oracle",
                   help="friction the DYC's yaw-rate bound and the APF planner use: oracle "
                   "(the true one: under the tires for the DYC, the map 1 s ahead for the "
                   "planner; the default, as reproduce's), nominal (0.85) or estimated (from "
                   "the estimated forces, loads and slips, jax4wis.friction; the planner then "
                   "uses the estimate at the car). The reference asks at most 0.8 of that "
                   "friction as lateral acceleration")
    c.add_argument("--keep-running-off-road", action="store_true",
                   help="go on simulating a car that has left the road (by default, as in "
                   "reproduce, a run is frozen there: its outcome is decided)")
    c.add_argument("--speed-kmh", type=_speed, default=80.0,
                   help="initial and target speed [km/h] (default 80)")
    c.add_argument("--seconds", type=_duration(), default=10.0,
                   help="duration [s] (default 10)")
    c.add_argument("--mu-low", type=_friction, default=0.2, help="patch friction (default 0.2)")
    c.add_argument("--patch", type=_finite, nargs=2, default=(45.0, 85.0), metavar=("X0", "X1"),
                   help="patch start and end [m] (default 45 85)")
    c.add_argument("--obstacle-x", type=_positive("obstacle distance"), default=60.0,
                   help="obstacle centre X [m] (default 60)")
    c.add_argument("--scenarios", type=_count, default=None,
                   help="run N random scenarios instead (scenarios.SIMULATE, the ranges of "
                   "reproduce's sweep: speed 40-120 km/h, obstacle 30-100 m, patch mu 0.1-0.85 "
                   "starting 0-120 m, 20-60 m long, a quarter split-mu)")
    c.add_argument("--seed", type=_seed, default=0, help="seed of the random scenarios")
    _output_args(c)

    r = sub.add_parser("reproduce", help="the paper's study end to end (the main job)",
                       description="The paper's study end to end: closed-loop training data "
                       "from the study's own loop, GP-EI tuning of the LSTM's hyperparameters "
                       "and three LSTM trainings with the configuration found (or "
                       "--pretrained), the paper scene for 4wisd-dyc with the "
                       "estimators none, ekf, ekf-mf (the EKF with a Magic Formula tire), lstm "
                       "and oracle and for fws and 4wis with oracle forces (--all-pairs: with "
                       "every estimator), the sensor-noise cases 1 and 2 for the EKFs and the "
                       "LSTM, and a Monte Carlo sweep of random friction scenarios per "
                       "estimator with 4wisd-dyc and for fws and 4wis with oracle forces, "
                       "each scene labelled feasible or not without a controller, all in batched "
                       "compiled runs sharded across the JAX devices. Writes results.json (every "
                       "number, units in key names; same seed, same file), timings.json, "
                       "trajectories.npz, figures like the paper's Figs. 7-17 and report.md, "
                       "which sets our numbers beside the paper's.")
    r.add_argument("--full", action="store_true",
                   help="paper scale: 1024 closed-loop training runs, 100 GP-EI trials over "
                   "Table II's ranges (each a 500-700-epoch training: days on a CPU), 1024 "
                   "sweep scenarios")
    r.add_argument("--bo-trials", type=int, default=None,
                   help="tune the LSTM's eight hyperparameters (Table II) by this many "
                   "GP-EI trials first, each a shortened training (default 8, 2-4 epochs; "
                   "--full 100 over Table II's ranges), then train the seeds with the "
                   "configuration found at full length; draws the Fig. 7 analogue. 0: no "
                   "tuning, the default configuration")
    r.add_argument("--epochs", type=int, default=None, metavar="N",
                   help="epochs of each seed's training (default 40; Table II: 500-700), "
                   "with the tuned learning-rate schedule stretched to them; not with "
                   "--full, whose trials are full trainings")
    r.add_argument("--pretrained", action="store_true",
                   help="use the shipped LSTM instead of training one")
    r.add_argument("--lstm-seeds", type=int, default=3, metavar="N",
                   help="train N LSTMs with training seeds seed..seed+N-1 on the same data "
                   "(default 3; one trained network is one sample): the report gives their "
                   "median and range; ignored with --pretrained")
    r.add_argument("--inputs", choices=("imu", "extended"), default="imu",
                   help="the trained LSTMs' inputs: imu, the paper's five IMU signals "
                   "(Table VI; default), or extended, also ax, ay, vx, the wheel speeds "
                   "and the last steer and torque commands (what the loop itself knows); "
                   "ignored with --pretrained")
    r.add_argument("--training-data", choices=("study", "random"), default="study",
                   help="the loop that makes the LSTMs' training data: study, the loop as "
                   "the study runs it (the paper's weights, the planner on the true "
                   "friction map; default, data drawn like the use, as the paper's were), "
                   "or random MPC weights (Q 1-50, R 1-1000) with the APF planned for the "
                   "nominal road; ignored with --pretrained")
    r.add_argument("--sequence-seconds", type=float, default=None, metavar="S",
                   help="[s] length of the LSTMs' training chunks, fixed instead of tuned "
                   "(default: the GP-EI stage chooses it, 1-4 s; 2 s without tuning; "
                   "Table II: 6.5 s, which did worse on held-out scenes with this data, "
                   "docs/estimators.md); at most the 10 s of each training run; ignored "
                   "with --pretrained")
    r.add_argument("--train-noise", type=int, choices=(0, 1, 2), default=0, metavar="CASE",
                   help="add Table VI's noise of case CASE to the LSTMs' training inputs, "
                   "a fresh draw each iteration (default 0: clean, as the paper trained); "
                   "1 gives much smaller force errors from noisy sensors and somewhat "
                   "larger from clean ones (docs/estimators.md); ignored with --pretrained")
    r.add_argument("--sweep", type=int, default=None,
                   help="sweep scenarios per estimator (default 256; --full 1024)")
    r.add_argument("--seconds", type=_duration(), default=10.0,
                   help="length of every run [s] (default 10, the paper's)")
    r.add_argument("--all-pairs", action="store_true",
                   help="fws and 4wis on the paper scene with every estimator too (8 more "
                   "compiled loops, about 4 minutes on 2 CPU cores)")
    r.add_argument("--seed", type=_seed, default=0, help="root seed (default 0)")
    _output_args(r)
    r.add_argument("--no-progress", action="store_true", help="no progress bars")
    r.add_argument("--compile-cache", metavar="DIR", default=None,
                   help="JAX's persistent compilation cache, so that a rerun skips most of "
                   "the compiling (default $JAX_COMPILATION_CACHE_DIR, else "
                   "~/.cache/jax4wis/xla; 'none': off)")
    r.add_argument("--host-devices", type=int, default=None, metavar="N",
                   help="split the CPU into N XLA devices; the batches are sharded over them "
                   "(default: one per core; 1: off; ignored if XLA_FLAGS sets a count)")
    g = r.add_argument_group(
        "several hosts", "run the same command on every host with the same options and "
        "its own --process-id; the batches are sharded over all hosts' devices and "
        "process 0 writes --out (the others write nothing)")
    g.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                   help="address of process 0, which every process can reach "
                   "(jax.distributed.initialize)")
    g.add_argument("--num-processes", metavar="N", type=int, default=None,
                   help="how many processes")
    g.add_argument("--process-id", metavar="K", type=int, default=None,
                   help="this one's, 0 to N-1")
    t = sub.add_parser("tune", help="GP-EI Bayesian optimisation of the LSTM's hyperparameters",
                       description="Tune the LSTM's eight training hyperparameters (Table II) "
                       "by GP-EI Bayesian optimisation; each trial trains on --data and scores "
                       "the best validation RMSE [N]. --space paper uses Table II's ranges "
                       "(hours per trial on a CPU), --space quick CPU-sized ones, --space budget the "
                       "shortened trainings of reproduce's tuning stage. Writes "
                       "trials.jsonl (every trial, before the next starts), trials/NNN/, "
                       "best_config.json, best/ and bo_progress.png (like the paper's Fig. 7). "
                       "The same command again resumes; a failed trial is recorded with its "
                       "reason and the search goes on.")
    t.add_argument("--data", required=True, metavar="DIR", help="training data set folder")
    t.add_argument("--out", required=True, metavar="RUN", help="run folder (created or resumed)")
    t.add_argument("--trials", type=_count, required=True, help="total number of trials")
    t.add_argument("--space", choices=("quick", "budget", "paper"), default="quick")
    t.add_argument("--seed", type=_seed, default=0, help="seed (default 0)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.add_argument("--host-devices", type=int, default=None, metavar="N",
                   help="split the CPU into N XLA devices and train each trial data-parallel "
                   "over them (default: one per core; 1: off)")
    tc = sub.add_parser(
        "tune-controller", help="tune MPC weights and DYC gains: gradient vs Bayesian",
        description="Tune 4wisd-dyc's eight numbers (MPC Q = q_phi, q_y and R = r; DYC "
        "eta, k1, k2, boundary layer phi, yaw-rate lag tau_r) over a batch of random "
        "friction scenarios, by gradient descent (Adam, optax) through the differentiable "
        "closed loop (plant, estimator, APF, MPC with its QP differentiated implicitly, DYC), "
        "or by the GP-EI Bayesian optimiser on the same smooth metric (departure from the "
        "APF path, side-slip and effort), and report it before and after on as many held-out "
        "scenarios. Both start from the tuned weights at their 0.01 s prediction step (mpc.TUNED) and DYCGains() and search "
        "a box of --range-factor either side in log space. Writes setup.json, "
        "scenarios.json, METHOD/history.jsonl (every evaluation, before the next), "
        "summary.json, tuning.png (metric against wall time) and report.md. The same "
        "command again resumes; a folder made with other settings is refused.")
    tc.add_argument("--method", choices=("gradient", "bayes", "both"), default="both",
                    help="gradient, bayes or both (default both, one after the other)")
    tc.add_argument("--scenarios", type=_count, default=8,
                    help="training scenarios, and as many held-out ones (default 8)")
    tc.add_argument("--seconds", type=_duration("horizon"), default=4.0,
                    help="closed-loop horizon per scenario [s] (default 4)")
    tc.add_argument("--estimator", choices=("oracle", "none", "ekf", "lstm"), default="oracle",
                    help="tire forces the controllers get (default oracle; lstm: the "
                    "shipped weights)")
    tc.add_argument("--steps", type=_count, default=100,
                    help="gradient evaluations (the first at the start; default 100)")
    tc.add_argument("--trials", type=_count, default=150,
                    help="Bayesian trials (the first at the start; default 150)")
    tc.add_argument("--budget-s", type=_positive("budget"), default=300.0,
                    help="wall-time budget per method [s], compilation excluded, summed over "
                    "resumes (default 300); a method stops at its count or its budget, "
                    "whichever comes first: raise them to continue a finished run")
    tc.add_argument("--lr", type=_positive("learning rate"), default=0.05,
                    help="Adam step size on the log-parameters (default 0.05)")
    tc.add_argument("--range-factor", type=_positive("range factor"), default=10.0,
                    help="search box [x0/f, x0*f] around the start (default 10)")
    tc.add_argument("--seed", type=_seed, default=0, help="training scenarios' seed; held-out "
                    "ones use seed + 1000 (default 0)")
    tc.add_argument("--out", required=True, metavar="RUN", help="run folder (created or resumed)")
    tc.add_argument("--no-progress", action="store_true", help="no progress bar")
    sub.add_parser("train", add_help=False,
                   help="train the LSTM tire-force estimator (see jax4wis train --help)")
    e = sub.add_parser("evaluate", help="tire-force RMSE of the EKF and the LSTM (Table III)",
                       description="Per-wheel tire-force RMSE (eq. 57, newtons) of the EKF and "
                       "the LSTM on held-out scenarios of a data set from `jax4wis generate` "
                       "(use another --seed than the training data's), each record filtered or "
                       "predicted from its first sample. Prints a Table III-like table beside "
                       "the paper's numbers; --out also writes evaluation.json.")
    e.add_argument("--data", required=True, metavar="DIR", help="held-out data set folder")
    e.add_argument("--lstm", default=None, metavar="DIR",
                   help="trained LSTM folder or run folder (default: the shipped weights)")
    e.add_argument("--estimators", default="ekf,lstm",
                   help="comma-separated, from ekf,lstm (default both)")
    e.add_argument("--noise-case", type=int, choices=(0, 1, 2), default=0,
                   help="sensor noise: 0 none, 1 or 2 (Table V for the EKF, VI for the LSTM)")
    e.add_argument("--ekf-covariance", choices=("paper", "matched"), default="paper",
                   help="EKF noise covariances (see simulate --help)")
    e.add_argument("--max-scenarios", type=_count, default=None,
                   help="use only the first N scenarios of the data set")
    e.add_argument("--seed", type=_seed, default=0, help="noise seed (default 0)")
    e.add_argument("--out", default=None, help="folder for evaluation.json (optional)")
    e.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    return p


#: the paper's Table III (RMSE [N], 4WISD-DYC, FL FR RL RR)
PAPER_TABLE_III = {
    "ekf": {"rmse_fx_N": [198.7, 205.7, 182.5, 184.1], "rmse_fy_N": [997.8, 717.7, 728.8, 519.3]},
    "lstm": {"rmse_fx_N": [128.3, 210.8, 158.9, 196.9], "rmse_fy_N": [295.1, 287.5, 250.5, 137.7]},
}


def rmse_table(results: dict, paper: dict | None = PAPER_TABLE_III) -> str:
    """A Table III-like text table: one row per estimator (ours, then the paper's)."""
    from jax4wis.params import WHEELS

    head = "".join(f"{'Fx ' + w:>9}" for w in WHEELS) + "".join(f"{'Fy ' + w:>9}" for w in WHEELS)
    lines = [f"{'RMSE [N]':<14}{head}"]
    for name, r in results.items():
        vals = [r["rmse_fx_N"][w] for w in WHEELS] + [r["rmse_fy_N"][w] for w in WHEELS]
        lines.append(f"{name.upper() + ' (ours)':<14}" + "".join(f"{v:9.1f}" for v in vals))
    for name in results:
        if paper and name in paper:
            vals = paper[name]["rmse_fx_N"] + paper[name]["rmse_fy_N"]
            lines.append(f"{name.upper() + ' (paper)':<14}" + "".join(f"{v:9.1f}" for v in vals))
    return "\n".join(lines)


def _host_devices(n):
    """Split the CPU into ``n`` XLA devices (``jax4wis.hostcpu``) before JAX starts."""
    from jax4wis import hostcpu

    try:
        hostcpu.request(n)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _cmd_tune(a):
    _host_devices(a.host_devices)
    from jax4wis.apps import tune_lstm

    _check_data(a.data)
    rundir.open_run_folder(a.out, "tune", inputs=[("--data", a.data)],
                           legacy=("trials.jsonl", "tune_data.json"))
    try:
        s = tune_lstm.tune(a.data, a.out, a.trials, space=a.space, seed=a.seed,
                           progress=not a.no_progress)
    except ValueError as err:  # bad data set, or a resume with other settings
        raise UsageError(str(err)) from None
    best = s.get("best_value_val_rmse_N")
    if s.get("best_trial") is None:  # every trial failed: there is no best to point at
        print(f"jax4wis tune: error: all {s['trials']} trials failed; their reasons are in "
              f"{a.out}/summary.json", file=sys.stderr)
        return 1
    print(f"tune: {s['trials']} trials ({s['failed']} failed); best validation RMSE "
          f"{'n/a' if best is None else f'{best:.1f} N'} with {s.get('best_params')} -> "
          f"{a.out}/best_config.json")
    return 0


def _cmd_tune_controller(a):
    from jax4wis.apps import tune_controller as ct

    if not a.range_factor > 1.0:
        raise UsageError(f"--range-factor must be > 1, got {a.range_factor:g}")
    try:
        setup = ct.Setup(estimator=a.estimator, seconds=a.seconds, n_scenarios=a.scenarios,
                         seed=a.seed, range_factor=a.range_factor)
        methods = ct.METHODS if a.method == "both" else (a.method,)
        rundir.open_run_folder(a.out, "tune-controller", legacy=("setup.json",))
        s = ct.tune(a.out, setup, methods, steps=a.steps, trials=a.trials,
                    budget_s=a.budget_s, lr=a.lr, progress=not a.no_progress)
    except ValueError as err:  # a resume with other settings, bad numbers, corrupt folder
        raise UsageError(str(err)) from None
    except FloatingPointError as err:
        print(f"jax4wis tune-controller: error: {err}", file=sys.stderr)
        return 1
    print(ct.report(s))
    print(f"tune-controller: -> {a.out}/summary.json, tuning.png, report.md")
    return 0


def _compile_cache(path):
    """Keep compiled programs on disk at ``path`` (None: the default; 'none': off)."""
    import jax

    if path == "none":
        jax.config.update("jax_compilation_cache_dir", None)
        return
    path = path or os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "jax4wis", "xla")
    jax.config.update("jax_compilation_cache_dir", path)


def _cmd_reproduce(a):
    _host_devices(a.host_devices)
    _compile_cache(a.compile_cache)
    from jax4wis.apps import reproduce

    if a.lstm_seeds < 1:
        raise UsageError(f"--lstm-seeds must be >= 1, got {a.lstm_seeds}")
    kw = {"pretrained": a.pretrained, "seconds": a.seconds, "seed": a.seed,
          "all_pairs": a.all_pairs, "lstm_seeds": a.lstm_seeds, "inputs": a.inputs,
          "training_data": a.training_data, "train_noise": a.train_noise,
          "sequence_seconds": a.sequence_seconds}
    if a.sweep is not None:
        if a.sweep < 0:
            raise UsageError(f"--sweep must be >= 0, got {a.sweep}")
        kw["sweep"] = a.sweep
    if a.epochs is not None:
        if a.epochs < 1:
            raise UsageError(f"--epochs must be >= 1, got {a.epochs}")
        if a.full:
            raise UsageError("--epochs: not with --full (its GP-EI trials are full "
                             "trainings, Table II's 500-700 epochs)")
        kw["epochs"] = a.epochs
    if a.bo_trials is not None:
        if a.bo_trials < 0:
            raise UsageError(f"--bo-trials must be >= 0, got {a.bo_trials}")
        kw["bo_trials"] = a.bo_trials
    try:
        cfg = (reproduce.ReproduceConfig.full(**kw) if a.full
               else reproduce.ReproduceConfig(**kw))
    except ValueError as err:
        raise UsageError(str(err)) from None
    n_steps = a.seconds * 100.0
    _check_size(a, f"reproduce with {cfg.sweep} sweep scenarios of {a.seconds:g} s",
                disk=13 * n_steps * _LOG_FLOATS * 4,
                memory=(cfg.sweep + 3) * n_steps * _LOG_FLOATS * 4 * _COPIES)
    dist = (a.coordinator, a.num_processes, a.process_id)
    if any(v is not None for v in dist):
        if any(v is None for v in dist):
            raise UsageError("--coordinator, --num-processes and --process-id go together")
        if a.num_processes < 1 or not 0 <= a.process_id < a.num_processes:
            raise UsageError(f"--process-id must be in 0..{a.num_processes - 1} and "
                             f"--num-processes >= 1, got {a.process_id} of {a.num_processes}")
        if a.process_id == 0:
            rundir.check_out(a.out, a.overwrite)  # before the others wait on this one
        import jax
        jax.distributed.initialize(a.coordinator, num_processes=a.num_processes,
                                   process_id=a.process_id)
        if a.process_id != 0:
            reproduce.run(None, cfg, progress=False, log=lambda m: None)
            return 0
    t0 = time.perf_counter()
    with rundir.atomic_folder(a.out, a.overwrite, command="reproduce") as tmp:
        res = reproduce.run(tmp, cfg, progress=not a.no_progress,
                            log=lambda m: print(f"reproduce: {m}", flush=True))
    ps = res["paper_scene"]
    parts = []
    for est in ("ekf", "lstm", "oracle"):
        m = ps.get(f"4wisd-dyc/{est}")
        if m is not None:
            parts.append(f"{est} {m['max_departure_m']:.2f} m")
    print(f"reproduce: done in {time.perf_counter() - t0:.0f} s; 4wisd-dyc max departure "
          f"{', '.join(parts)} (paper: ekf 1.28 m, lstm 0.32 m) -> {a.out}/report.md")
    return 0


def _cmd_evaluate(a):
    from jax4wis import datagen, ekf, evaluation, training
    from jax4wis.params import VehicleParams

    names = [n.strip() for n in a.estimators.split(",") if n.strip()]
    bad = [n for n in names if n not in ("ekf", "lstm")]
    if bad or not names:
        raise UsageError(f"--estimators: from ekf,lstm, got {a.estimators!r}")
    meta = _check_data(a.data)
    inputs = [("--data", a.data)]
    if "lstm" in names:
        est, path = _load_lstm(a.lstm)
        inputs.append(("--lstm", path))
    if a.out:
        rundir.check_out(a.out, a.overwrite, inputs)  # before the work, not after
    n_all = int(meta["scenarios_written"])
    scen = list(range(min(n_all, a.max_scenarios or n_all)))
    results, config = {}, {"data": os.path.abspath(a.data), "scenarios": len(scen),
                           "rate_hz": meta["rate_hz"], "noise_case": a.noise_case,
                           "seed": a.seed}
    t0 = time.perf_counter()
    if "ekf" in names:
        cfg = ekf.EKFConfig() if a.ekf_covariance == "paper" else ekf.EKFConfig.matched()
        try:
            results["ekf"] = evaluation.evaluate_ekf(VehicleParams(), cfg, a.data, scen,
                                                     a.noise_case, a.seed)
        except (ValueError, OSError) as err:
            raise UsageError(f"--data {a.data}: {err}") from None
        except FloatingPointError as err:
            raise RuntimeError(f"EKF: {err}") from None
        config["ekf_covariance"] = a.ekf_covariance
    if "lstm" in names:
        try:
            results["lstm"] = training.evaluate(est, a.data, scen, noise_case=a.noise_case,
                                                seed=a.seed)
        except datagen.DataError as err:
            raise UsageError(f"--data {a.data}: {err}") from None
        except ValueError as err:  # e.g. the LSTM's rate is not the data's
            raise UsageError(f"--lstm {path}: {err}") from None
        config["lstm"] = path
    print(f"per-wheel tire-force RMSE on {len(scen)} held-out scenarios of {a.data}, "
          f"noise case {a.noise_case} ({time.perf_counter() - t0:.1f} s); the paper's rows are "
          "its Table III (CarSim, one closed-loop run)")
    print(rmse_table(results))
    if a.out:
        with rundir.atomic_folder(a.out, a.overwrite, inputs, command="evaluate") as tmp:
            with open(os.path.join(tmp, "evaluation.json"), "w") as fh:
                json.dump({"config": config, "results": results,
                           "paper_table_iii": PAPER_TABLE_III}, fh, indent=1)
    return 0


def _check_data(path) -> dict:
    """The metadata of the data set ``--data path``, every shard opened: a damaged data
    set is a one-line usage error before any work."""
    from jax4wis import datagen

    try:
        return datagen.check_data_set(path)
    except datagen.DataError as err:
        raise UsageError(f"--data {path}: {err}") from None


def _load_lstm(path):
    """(Estimator, folder) from a trained-LSTM folder, a run folder (its best/), or the
    shipped default; a missing or corrupt checkpoint is a one-line usage error."""
    from jax4wis import lstm

    path = os.path.abspath(path or lstm.DEFAULT_WEIGHTS)
    if os.path.isdir(os.path.join(path, "best")):
        path = os.path.join(path, "best")
    try:
        est, _ = lstm.load(path)
    except (OSError, ValueError) as e:
        raise UsageError(f"--lstm {path}: {e}") from None
    return est, path


def simulate_config(a):
    """(MPC weights, LoopConfig) of ``simulate``'s arguments: with the default flags,
    those of every ``reproduce`` run (``apps.reproduce.loop_config``, ``reproduce.WEIGHTS``)."""
    import dataclasses

    from jax4wis import ekf, mpc
    from jax4wis.apps import reproduce

    weights = reproduce.WEIGHTS if a.weights == "paper" else mpc.TUNED
    cfg = reproduce.loop_config(a.controller, a.estimator, False)
    if a.weights == "tuned":
        cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, dt_pred=cfg.mpc.dt))
    cfg = dataclasses.replace(
        cfg, noise_case=a.noise_case, stop_off_road=not a.keep_running_off_road,
        dyc=dataclasses.replace(cfg.dyc, mu_mode=a.mu_mode),
        plan_friction="estimated" if a.mu_mode == "estimated" else "scene",
        ekf=ekf.EKFConfig() if a.ekf_covariance == "paper" else ekf.EKFConfig.matched())
    return weights, cfg


def _cmd_simulate(a):
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jax4wis import closed_loop, hostcpu, metrics, scenarios
    from jax4wis.apps import plots
    from jax4wis.params import VehicleParams

    if a.patch[1] <= a.patch[0]:
        raise UsageError(f"--patch: end {a.patch[1]} must be beyond start {a.patch[0]}")
    params = VehicleParams()
    weights, cfg = simulate_config(a)
    lstm_est, lstm_path = None, None
    if a.estimator == "lstm":
        lstm_est, lstm_path = _load_lstm(a.lstm)
        try:
            closed_loop._check_lstm(cfg, lstm_est)
        except ValueError as e:
            raise UsageError(f"--lstm {lstm_path}: {e}") from None
    n = int(round(a.seconds / cfg.plant.control_dt))
    if n < 2:
        raise UsageError(f"--seconds {a.seconds} is shorter than two control steps")
    inputs = [("--lstm", lstm_path)] if lstm_path else []
    rundir.check_out(a.out, a.overwrite, inputs)
    n_scen = a.scenarios or 1
    _check_size(a, f"simulate of {n_scen} scenario(s) x {a.seconds:g} s",
                memory=n_scen * n * _LOG_FLOATS * 4 * _COPIES)
    if a.scenarios is None:
        specs = [{"mu_low": a.mu_low, "patch_x0_m": a.patch[0], "patch_x1_m": a.patch[1],
                  "speed_kmh": a.speed_kmh, "obstacle_x_m": a.obstacle_x,
                  "noise_seed": a.seed % (2**31 - 1)}]
    else:
        specs = scenarios.sample(scenarios.SIMULATE, a.scenarios, a.seed, SIMULATE_STREAM)
    planner = "oracle" if a.mu_mode == "oracle" else "nominal"
    scen = scenarios.batch(specs, noise_gain=1.0, dtype=jnp.float32, planner=planner)
    with rundir.atomic_folder(a.out, a.overwrite, inputs, command="simulate") as tmp:
        run = hostcpu.jit(jax.vmap(
            lambda sc: closed_loop.simulate(params, weights, sc, n, cfg, lstm_est)[1]))
        t0 = time.perf_counter()
        logs = jax.block_until_ready(run(scen))
        wall = time.perf_counter() - t0
        rows = []
        for i, sp in enumerate(specs):
            g = jax.tree.map(lambda v: np.asarray(v)[i], logs)
            sc_i = jax.tree.map(lambda v: v[i], scen)
            if not metrics.finite(g):
                bad = [k for k, v in g._asdict().items() if not np.all(np.isfinite(v))]
                rows.append({"scenario": sp, "metrics": None, "nonfinite_fields": bad})
                continue
            m = metrics.compute(g, sc_i.scene, float(sc_i.speed), params, cfg.plant.control_dt,
                                a.seconds)
            rows.append({"scenario": sp, "metrics": m})
        config = {"controller": a.controller, "estimator": a.estimator, "weights": a.weights,
                  "mpc_weights": {k: float(v) for k, v in vars(weights).items()},
                  "mu_mode": a.mu_mode, "planner_mu": planner, "seconds": a.seconds, "seed": a.seed,
                  "noise_case": a.noise_case, "ekf_covariance": a.ekf_covariance,
                  "lstm": lstm_path,
                  "ranges": None if a.scenarios is None else scenarios.SIMULATE.to_json(),
                  "loop": json.loads(json.dumps(dataclasses.asdict(cfg), default=str))}
        result = {"config": config, "runs": rows, "wall_s_including_compile": round(wall, 2)}
        ok_rows = [r for r in rows if r["metrics"] is not None]
        if len(rows) > 1:
            ms = [r["metrics"] for r in ok_rows]
            # metrics.summarize: rates over all runs, a non-finite one counted off the road
            result["summary"] = {
                "scenarios": len(rows), **metrics.summarize(r["metrics"] for r in rows),
                "qp_not_converged_steps_total": int(sum(m["qp_not_converged_steps"] for m in ms)),
            }
            if ok_rows:
                plots.sweep(ok_rows, tmp)
        elif ok_rows:
            g = {k: np.asarray(v)[0] for k, v in logs._asdict().items()}
            g["t_s"] = np.arange(1, n + 1) * cfg.plant.control_dt
            sc0 = jax.tree.map(lambda v: v[0], scen)
            x_ref, y_ref = metrics.reference_path(sc0.scene, float(sc0.speed), a.seconds)
            noise = f", noise case {a.noise_case}" if a.noise_case else ""
            plots.closed_loop(g, sc0.scene, sc0.road, x_ref, y_ref, tmp, title=(
                f"{a.controller}, {a.estimator} forces{noise}, {a.weights} weights, "
                f"mu {MU_NOMINAL:g} -> {specs[0]['mu_low']:g} -> {MU_NOMINAL:g}"))
            plots.forces(g, tmp, a.estimator + noise)
        with open(os.path.join(tmp, "results.json"), "w") as fh:
            json.dump(result, fh, indent=1)
    bad = [i for i, r in enumerate(rows) if r["metrics"] is None]
    if bad:
        print(f"jax4wis simulate: error: {len(bad)} of {len(rows)} run(s) went non-finite "
              f"(scenario {', '.join(map(str, bad[:10]))}); recorded in {a.out}/results.json",
              file=sys.stderr)
        return 1
    m = rows[0]["metrics"]
    first = ("first: non-finite" if m is None else
             f"first: max departure {m['max_departure_m']:.2f} m, "
             f"clearance {m['min_obstacle_clearance_m']:.2f} m, left road {m['left_road']}, "
             f"QP not converged {m['qp_not_converged_steps']}")
    print(f"simulate {a.controller}/{a.estimator}: {len(rows)} scenario(s), {n} steps, "
          f"{wall:.1f} s (compile included); {first} -> {a.out}")
    return 0


def _cmd_open_loop(a):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jax4wis import rollout, vehicle
    from jax4wis.apps import plots
    from jax4wis.params import PlantConfig, RoadParams, VehicleParams

    amp_deg, period = manoeuvres.DEFAULTS[a.manoeuvre]
    amp_deg = amp_deg if a.amplitude_deg is None else a.amplitude_deg
    period = period if a.period_s is None else a.period_s
    if abs(amp_deg) > 90:
        raise UsageError(f"--amplitude-deg must be within +-90 deg, got {amp_deg}")
    cfg = PlantConfig()
    n = int(round(a.seconds / cfg.control_dt))
    if n < 1:
        raise UsageError(f"--seconds {a.seconds} is shorter than one control step")
    # the trajectory: about 100 floats per control step (states, outputs, commands)
    _check_size(a, f"open-loop of {a.seconds:g} s", disk=n * 100 * 8,
                memory=n * 100 * 4 * _COPIES)
    with rundir.atomic_folder(a.out, a.overwrite, command="open-loop") as tmp:
        params = VehicleParams()
        road = (RoadParams.patch(a.mu, *a.patch) if a.patch else RoadParams.uniform(a.mu))
        speed = units.kmh(a.speed_kmh)
        man = manoeuvres.make(a.manoeuvre, units.deg(amp_deg), t0=a.start_s, period=period,
                              rear_ratio=a.rear_ratio, torque_amp=a.torque_amp)
        t = np.arange(1, n + 1) * cfg.control_dt

        @jax.jit
        def run(key):
            steer, torque = manoeuvres.commands(params, man, jnp.asarray(t - cfg.control_dt),
                                                speed, key)
            s0 = vehicle.initial_state(params, speed)
            _, (states, outs) = rollout.simulate(params, road, s0, vehicle.Command(steer, torque),
                                                 cfg)
            return steer, torque, states, outs

        t_start = time.perf_counter()
        steer, torque, states, outs = jax.block_until_ready(run(jax.random.key(a.seed)))
        wall = time.perf_counter() - t_start
        arrays = {"t_s": t, "steer_cmd_rad": steer, "torque_cmd_Nm": torque}
        arrays.update({f"state_{k}": v for k, v in vars(states).items()})
        arrays.update({f"out_{k}": v for k, v in outs._asdict().items()})
        arrays = {k: np.asarray(v) for k, v in arrays.items()}
        bad = [k for k, v in arrays.items() if not np.all(np.isfinite(v))]
        if bad:
            raise RuntimeError(f"simulation went non-finite in {', '.join(bad)}")
        np.savez(os.path.join(tmp, "trajectory.npz"), **arrays)
        plots.open_loop(arrays, road, tmp, title=f"{a.manoeuvre}, {a.speed_kmh:g} km/h, "
                        f"mu {a.mu:g}" + (f", patch {a.patch}" if a.patch else ""))
        cfg_json = {k: v for k, v in vars(a).items() if k not in ("func",)}
        cfg_json.update(amplitude_deg=amp_deg, period_s=period, plant_dt_s=cfg.dt,
                        control_dt_s=cfg.control_dt)
        with open(os.path.join(tmp, "config.json"), "w") as f:
            json.dump(cfg_json, f, indent=1, sort_keys=True)
    print(f"open-loop {a.manoeuvre}: {n} control steps in {wall:.1f} s (compile included); "
          f"max |ay| {np.abs(arrays['out_ay']).max() / units.G:.2f} g, "
          f"max |yaw rate| {units.to_deg(np.abs(arrays['state_r']).max()):.1f} deg/s -> {a.out}")
    return 0


def _cmd_generate(a):
    from jax4wis import datagen, loopdata
    from jax4wis.params import PlantConfig

    if a.source == "closed-loop":
        if a.rate_hz is not None and a.rate_hz != loopdata.RATE_HZ:
            raise UsageError(f"--rate-hz: closed-loop data comes at the control rate, "
                             f"{loopdata.RATE_HZ:g} Hz, got {a.rate_hz:g}")
        a.rate_hz = loopdata.RATE_HZ
    a.rate_hz = 1000.0 if a.rate_hz is None else a.rate_hz
    try:
        PlantConfig.at_rate(a.rate_hz)
    except ValueError as e:
        raise UsageError(f"--rate-hz: {e}") from None
    if int(round(a.seconds * a.rate_hz)) < 1:
        raise UsageError(f"--seconds {a.seconds} at {a.rate_hz} Hz gives no sample")
    samples = int(round(a.seconds * a.rate_hz))
    chunk = min(a.chunk, 64) if a.source == "closed-loop" else a.chunk
    _check_size(a, f"generate of {a.scenarios} scenarios x {samples} samples",
                disk=a.scenarios * samples * _DATA_FLOATS * 4,
                memory=min(chunk, a.scenarios) * samples * _DATA_FLOATS * 4 * _COPIES)
    # a killed or interrupted generate keeps its temporary folder; the same command
    # again takes it over and goes on from the next shard
    resume = {"command": "generate", "source": a.source, "scenarios": a.scenarios,
              "seconds": a.seconds, "rate_hz": a.rate_hz, "seed": a.seed, "chunk": chunk}
    t0 = time.perf_counter()
    with rundir.atomic_folder(a.out, a.overwrite, command="generate", resume=resume) as tmp:
        if a.source == "closed-loop":
            meta = loopdata.generate(tmp, a.scenarios, a.seconds, a.seed,
                                     chunk=chunk, progress=not a.no_progress)
        else:
            meta = datagen.generate(tmp, a.scenarios, a.seconds, a.rate_hz, a.seed,
                                    chunk=a.chunk, progress=not a.no_progress)
    wall = time.perf_counter() - t0
    msg = (f"generate: {meta['scenarios_written']} scenarios x {a.seconds:g} s at "
           f"{a.rate_hz:g} Hz in {len(meta['shards'])} shards, {wall:.1f} s -> {a.out}")
    if meta["dropped"]:
        ids = ", ".join(str(d["index"]) for d in meta["dropped"])
        msg += f"\n  dropped {len(meta['dropped'])} non-finite scenarios (seed {a.seed}, index {ids})"
    print(msg)
    return 0


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM (a scheduler's or ``kill``'s stop) acts like Ctrl-C: the
    command's own interrupt handling runs (temporary folders removed, or kept where
    resumable); outside the main thread (no signals there) that part does nothing.
    Warnings are printed as one line each."""
    def handler(signum, frame):
        raise KeyboardInterrupt
    def one_line(message, category, filename, lineno, file=None, line=None):
        print(f"jax4wis: warning: {message}", file=sys.stderr if file is None else file)

    shown = warnings.showwarning
    warnings.showwarning = one_line   # a warning is one line for a user, as errors are
    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:
        old = None
    try:
        yield
    finally:
        warnings.showwarning = shown
        if old is not None:
            signal.signal(signal.SIGTERM, old)


def error_line(exc) -> str | None:
    """One line for an error a user can act on (a file, a size, a value), or None for
    one that is a bug."""
    if isinstance(exc, OSError):
        what = exc.filename if exc.filename is not None else ""
        return f"{what}: {exc.strerror or exc}".lstrip(": ")
    if isinstance(exc, MemoryError) or "RESOURCE_EXHAUSTED" in str(exc):  # host or XLA
        return "out of memory; make the job smaller (fewer scenarios, shorter runs)"
    if isinstance(exc, (OverflowError, ValueError)):
        return f"{exc}"
    return None


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    with sigterm_as_interrupt():
        if argv[:1] == ["train"]:  # its own parser (``jax4wis.apps.train``)
            from jax4wis.apps import train as train_cli
            return train_cli.main(argv[1:])
        return _main(argv)


def _main(argv):
    parser = _build_parser()
    a = None
    try:
        a = parser.parse_args(argv)
        return {"open-loop": _cmd_open_loop, "generate": _cmd_generate,
                "simulate": _cmd_simulate, "evaluate": _cmd_evaluate,
                "reproduce": _cmd_reproduce, "tune": _cmd_tune,
                "tune-controller": _cmd_tune_controller}[a.command](a)
    except (UsageError, rundir.OutputError) as e:
        msg = str(e)
        if not msg.startswith("jax4wis"):
            msg = f"jax4wis {getattr(a, 'command', '')}: error: {msg}".replace("  ", " ")
        print(msg.splitlines()[0], file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        cmd = getattr(a, "command", None)
        if cmd in ("tune", "tune-controller", "generate"):
            print(f"jax4wis {cmd}: interrupted; the same command resumes "
                  f"{'from ' + a.out if cmd != 'generate' else 'where it stopped'}",
                  file=sys.stderr)
        else:
            print("jax4wis: interrupted; no output written", file=sys.stderr)
        return 130
    except RuntimeError as e:  # e.g. a simulation that went non-finite: nothing was written
        print(f"jax4wis: error: {str(e).splitlines()[0]}; no output written", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 (one line, not a traceback, for the user)
        line = error_line(e)
        cmd = getattr(a, "command", "") or ""
        if line is None:
            if os.environ.get("JAX4WIS_TRACEBACK"):
                raise
            print(f"jax4wis {cmd}: internal error: {type(e).__name__}: "
                  f"{str(e).splitlines()[0] if str(e) else ''} (JAX4WIS_TRACEBACK=1 shows "
                  "where)", file=sys.stderr)
            return 1
        print(f"jax4wis {cmd}: error: {line.splitlines()[0]}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
