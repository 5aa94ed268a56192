"""Gradient through the closed loop: d J / d (MPC weights), checked by finite differences.

J [m^2] is the mean squared lateral deviation of the car from the APF reference path
(the path from the start, as ``metrics.compute`` measures departures) over a short run
of the paper's scene (4wisd-dyc, oracle tire forces). ``jax.grad`` goes through the
plant, the APF, the MPC (its QP by implicit differentiation) and the DYC, with one
``jax.checkpoint`` per control step; then a central finite difference of J along one
direction checks the gradient's projection on it. Float64, QPs solved to 1e-8 (the
settings of ``controller_tuning.loop_config``): at float32 and the loop's 1e-3 QP
tolerance J is rough at the scale of small steps and finite differences mean little.

    python sim/loop_gradient.py --out runs/loop-gradient               # 1 s, mpc.TUNED
    python sim/loop_gradient.py --weights 1 1 1000 --out runs/lg-paper # the paper's Q, R
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jax4wis import apf, closed_loop, controller_tuning, hostcpu, mpc, qp, scenarios
from jax4wis.params import VehicleParams

NAMES = ("q_phi", "q_y", "r")
#: units of dJ/dw: J [m^2] over q_phi [1/rad^2], q_y [1/m^2], r [1/rad^2]
GRAD_UNITS = ("m2_rad2", "m4", "m2_rad2")


def objective(params, scen, n_steps, cfg):
    """``J(w (3,)) -> (J [m^2], QP failures)``: mean squared deviation from the APF path."""
    dt = cfg.plant.control_dt

    def J(w):
        weights = mpc.MPCWeights(*(w[i] for i in range(3)), toe=mpc.TUNED.toe)
        _, log = closed_loop.simulate(params, weights, scen, n_steps, cfg, checkpoint=True)
        # the reference from the start, 20 % longer than the run (the car may outrun it)
        _, y_ref, x_ref = apf.local_path(scen.scene, 0.0, 0.0, scen.speed,
                                         int(1.2 * n_steps), dt)
        dev = log.y - jnp.interp(log.x, x_ref, y_ref)
        # a QP that did not converge holds its steer and passes no gradient: count them
        return jnp.mean(dev**2), jnp.sum(log.qp_status != qp.SOLVED)
    return J


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split(
        "\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/loop-gradient", help="folder for the JSON")
    ap.add_argument("--seconds", type=float, default=1.0, help="closed-loop horizon [s]")
    ap.add_argument("--weights", type=float, nargs=3, metavar=("Q_PHI", "Q_Y", "R"),
                    default=[float(getattr(mpc.TUNED, k)) for k in NAMES],
                    help="MPC weights q_phi [1/rad^2], q_y [1/m^2], r [1/rad^2] "
                         "(default mpc.TUNED: 50 50 1)")
    ap.add_argument("--obstacle-x", type=float, default=30.0,
                    help="obstacle centre [m] (default 30, nearer than the paper's 60 m, "
                         "so the APF path swerves within a short run)")
    ap.add_argument("--mu-low", type=float, default=scenarios.PAPER["mu_low"],
                    help="friction of the patch [-] (default 0.2)")
    ap.add_argument("--step", type=float, default=1e-4,
                    help="finite-difference step, relative to the weights (default 1e-4)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the check's direction")
    a = ap.parse_args(argv)
    if not 0.05 <= a.seconds or not all(w > 0 for w in a.weights) or not a.step > 0:
        ap.error("need --seconds >= 0.05, --weights > 0 and --step > 0")
    os.makedirs(a.out, exist_ok=True)

    with jax.enable_x64(True):
        # the loop settings the controller tuning differentiates: QPs to 1e-8
        setup = controller_tuning.Setup(seconds=a.seconds, qp_tol=1e-8)
        cfg = controller_tuning.loop_config(setup)
        n_steps = int(round(a.seconds / cfg.plant.control_dt))
        spec = {**scenarios.PAPER, "mu_low": a.mu_low, "obstacle_x_m": a.obstacle_x}
        scen = scenarios.from_spec(spec, dtype=jnp.float64)
        J = objective(VehicleParams(), scen, n_steps, cfg)
        w0 = jnp.asarray(a.weights, jnp.float64)

        value_and_grad = hostcpu.jit(jax.value_and_grad(J, has_aux=True))
        t0 = time.perf_counter()
        (j0, fails), grad = value_and_grad(w0)
        t_grad = time.perf_counter() - t0   # compile + run
        # the check's direction: random signs and sizes, relative to each weight (the
        # weights differ by orders of magnitude), so the step is relative too
        d = w0 * jnp.asarray(np.random.default_rng(a.seed).normal(size=3))
        # the shifted values from the same compiled function (its gradient unused): at
        # these horizons compiling a forward-only loop would cost more than it saves
        t0 = time.perf_counter()
        jp, jm = (value_and_grad(w0 + s * a.step * d)[0][0] for s in (1, -1))
        t_fd = time.perf_counter() - t0
        fd = float((jp - jm) / (2 * a.step))
        an = float(grad @ d)

    rel = abs(an - fd) / max(abs(fd), 1e-300)
    res = {"scene": spec, "seconds": a.seconds, "qp_tol": setup.qp_tol, "dtype": "float64",
           "weights": dict(zip(NAMES, a.weights)), "J_m2": float(j0),
           "qp_failures": int(fails),
           "gradient": {f"dJ_d{k}_{u}": float(g) for k, u, g in zip(NAMES, GRAD_UNITS, grad)},
           "check": {"direction": dict(zip(NAMES, np.asarray(d).tolist())),
                     "relative_step": a.step, "grad_dot_direction_m2": an,
                     "central_difference_m2": fd, "relative_error": rel},
           "wall_s": {"value_and_grad": round(t_grad, 2), "finite_difference": round(t_fd, 2)}}
    print(f"J = {float(j0):.6e} m^2 over {a.seconds:g} s ({int(fails)} QPs not converged)")
    for k, v in res["gradient"].items():
        print(f"  {k} = {v:+.6e}")
    print(f"along d: grad . d = {an:+.8e}, central difference {fd:+.8e}, relative error "
          f"{rel:.2e} (value_and_grad {t_grad:.0f} s, finite difference {t_fd:.0f} s, "
          "with compilation)")
    with open(os.path.join(a.out, "loop-gradient.json"), "w") as f:
        json.dump(res, f, indent=1)
    print(f"-> {a.out}/loop-gradient.json")
    return res


if __name__ == "__main__":
    main()
