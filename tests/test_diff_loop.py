"""Gradients of the closed loop (issue: differentiable closed loop): the QP's implicit
gradient and the whole loop's reverse-mode gradient against central finite differences
in float64."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax4wis import apf, controller_tuning as ct, mpc, qp, rundir, scenarios
from jax4wis.apps import tune_controller
from jax4wis.params import VehicleParams

P = VehicleParams()
CFG = mpc.MPCConfig(dt_pred=0.01)  # prediction step = control period (the tuned weights' setting)


def _mpc_first_moves(wv, x0, u0, fx, ref, implicit):
    w = mpc.MPCWeights(q_phi=wv[0], q_y=wv[1], r=wv[2])
    a, b, f0 = mpc.linearize(P, x0, u0, fx)
    f_mat, h_mat, e_vec = mpc.condense(*mpc.augment(*mpc.discretize(a, b, f0, x0, u0, CFG.dt)),
                                       CFG.n_pred, CFG.n_ctrl)
    p, q, am, lo, hi, xs, soft = mpc.build_qp(CFG, w, f_mat, h_mat, e_vec,
                                              jnp.concatenate([x0, u0]), ref, u0)
    solve = qp.solve_implicit if implicit else qp.solve
    res = solve(p, q, am, lo, hi, x_scale=xs, soft=soft,
                settings=qp.QPSettings(tol=1e-10, maxiter=20000, rho_soft=10.0))
    return res.z, res.status


def test_mpc_qp_implicit_gradient_matches_finite_differences():
    """d(c . dU*)/d(Q, R) of a real MPC QP with some moves at their rate bound and some
    free: implicit differentiation against central differences of re-solved QPs."""
    with jax.enable_x64(True):
        x0 = jnp.array([22.2, 0.0, 0.0, 0.0, 0.0])
        u0 = jnp.array([0.01, -0.02, 0.015, 0.0])
        fx = jnp.array([50.0, -80.0, 120.0, 30.0])
        phi, y, _ = apf.local_path(apf.Scene(), 30.0, 0.0, x0[0], CFG.n_pred, CFG.dt)
        ref = jnp.stack([phi, y], 1).reshape(-1)
        w0 = jnp.array([5.0, 5.0, 1.0])
        fwd = jax.jit(functools.partial(_mpc_first_moves, implicit=False))
        z, status = fwd(w0, x0, u0, fx, ref)
        assert int(status) == qp.SOLVED
        at_bound = np.isclose(np.abs(np.asarray(z)), CFG.du_max * CFG.dt, rtol=1e-6)
        assert 0 < at_bound.sum() < z.size   # a mixed active set
        c = jnp.asarray(np.random.default_rng(0).normal(size=z.size))
        g = jax.jit(jax.grad(lambda wv: c @ _mpc_first_moves(wv, x0, u0, fx, ref, True)[0]))(w0)
        fd = []
        for i in range(3):
            e = jnp.zeros(3).at[i].set(1e-6 * w0[i])
            fd.append((c @ fwd(w0 + e, x0, u0, fx, ref)[0] - c @ fwd(w0 - e, x0, u0, fx, ref)[0])
                      / (2 * e[i]))
        np.testing.assert_allclose(np.asarray(g), np.asarray(fd), rtol=1e-4)


def test_soft_qp_implicit_gradient_matches_finite_differences():
    """A QP with hard rows and soft rows outside their bounds: gradient of c . z* with
    respect to every piece of data (P, q, A, l, u, soft bounds and weights)."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        n, m, k = 6, 6, 5
        g = rng.normal(size=(n, n))
        data = dict(P=jnp.asarray(g @ g.T + 0.5 * np.eye(n)), q=jnp.asarray(10 * rng.normal(size=n)),
                    A=jnp.asarray(np.eye(n)[:m] + 0.1 * rng.normal(size=(m, n))),
                    l=-jnp.ones(m), u=jnp.ones(m), S=jnp.asarray(rng.normal(size=(k, n))),
                    ls=-0.3 * jnp.ones(k), us=0.3 * jnp.ones(k), w1=jnp.full(k, 0.0),
                    w2=jnp.full(k, 20.0))
        c = jnp.asarray(rng.normal(size=n))

        def f(d, implicit):
            soft = qp.Soft(d["S"], d["ls"], d["us"], d["w1"], d["w2"])
            solve = qp.solve_implicit if implicit else qp.solve
            res = solve(d["P"], d["q"], d["A"], d["l"], d["u"], soft=soft,
                        settings=qp.QPSettings(tol=1e-11, maxiter=50000))
            return c @ res.z, res

        _, res = jax.jit(f, static_argnums=1)(data, False)
        assert int(res.status) == qp.SOLVED
        z = np.asarray(res.z)
        sz = np.asarray(data["S"]) @ z
        assert np.any(np.abs(sz) > 0.3 + 1e-3)   # soft rows in play
        az = np.asarray(data["A"]) @ z
        assert np.any(np.isclose(np.abs(az), 1.0, atol=1e-8))   # a hard row active
        grad = jax.jit(jax.grad(lambda d: f(d, True)[0]))(data)
        fwd = jax.jit(lambda d: f(d, False)[0])
        touched = []
        for name, v in data.items():
            if name == "w1":
                continue   # a linear penalty on rows outside their bounds: kink at 0
            direction = jnp.asarray(rng.normal(size=v.shape))
            h = 1e-6
            fd = (fwd({**data, name: v + h * direction})
                  - fwd({**data, name: v - h * direction})) / (2 * h)
            an = jnp.sum(grad[name] * direction)
            # relative to the sum's size without cancellation (the dual block's ridge,
            # sqrt(eps), biases the gradient by about 1e-4 of its scale)
            size = float(jnp.sum(jnp.abs(grad[name] * direction)))
            assert abs(float(an) - float(fd)) <= 1e-3 * size + 1e-8, (name, float(an), float(fd))
            touched.append(name) if size > 1e-6 else None
        # every piece but the lower bounds (no row sits at one) moves the solution
        assert touched == ["P", "q", "A", "u", "S", "ls", "us", "w2"], touched


# one compiled closed loop (float64, 0.5 s, two scenarios) serves the gradient check
# and the tuning-run tests below: its gradient takes a minute to compile
SETUP = ct.Setup(seconds=0.5, n_scenarios=2, qp_tol=1e-8, estimator="lstm")
SPECS = [{"mu_low": 0.3, "patch_x0_m": 5.0, "patch_x1_m": 40.0, "speed_kmh": 80.0,
          "obstacle_x_m": 15.0, "noise_seed": 0},
         {"mu_low": 0.5, "patch_x0_m": 8.0, "patch_x1_m": 30.0, "speed_kmh": 70.0,
          "obstacle_x_m": 18.0, "noise_seed": 1}]


@pytest.fixture(scope="module")
def problem():
    """A tuning Problem on the two scenarios above (training and held-out), float64,
    with the shipped LSTM estimating the tire forces (its weights cast to float64, so
    the whole loop runs in float64)."""
    from jax4wis import lstm

    with jax.enable_x64(True):
        est, _ = lstm.load(lstm.DEFAULT_WEIGHTS)   # float32 on disk
        est = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), est)
        prob = tune_controller.Problem(SETUP, lstm_est=est, log=lambda *a: None)
        prob.specs = {"train": SPECS, "held_out": SPECS[::-1]}
        prob.scens = {k: scenarios.batch(v) for k, v in prob.specs.items()}
        yield prob


def test_closed_loop_gradient_matches_finite_differences(problem):
    """Gradient of the tuning surrogate over 0.5 s of two friction scenarios (obstacle
    15-18 m ahead, so the APF reference swerves; low-mu patches) with respect
    to the eight controller parameters, through plant, LSTM estimator, MPC (implicit
    QP gradient) and DYC: each component against a finite difference, float64.

    The QPs are solved to 1e-8 here. At the loop's default tolerance (1e-3) some end
    unpolished, and the implicit gradient (of the exact QP solutions) then differs from
    finite differences of the loop as run by up to about 15 % (measured on this case).
    """
    theta = np.log(problem.x0)
    j, aux, grad = problem.value_and_grad(theta)
    assert np.all(np.isfinite(grad)) and np.isfinite(j)
    assert int(np.sum(aux["qp_failures"])) == 0
    # forward differences (9 loop runs, not 16: this is the suite's slowest test); their
    # truncation error, h |J''| / 2 ~ 1e-5 relative, is far below the 2 % asked. The
    # base value comes from the same compiled forward run as the shifted ones.
    h = 1e-5
    j0 = problem.forward(theta)[0]
    fd = np.array([(problem.forward(theta + h * e)[0] - j0) / h for e in np.eye(theta.size)])
    scale = np.max(np.abs(fd))
    assert scale > 1e-3   # the parameters matter over this horizon
    err = np.abs(grad - fd)
    big = np.abs(fd) > 1e-2 * scale
    assert big.sum() >= 6, (fd, ct.PARAM_NAMES)
    np.testing.assert_array_less(err[big], 0.02 * np.abs(fd[big]),
                                 err_msg=f"grad {grad}\nfd {fd}")
    np.testing.assert_array_less(err, 1e-3 * scale + 0.02 * np.abs(fd))


def test_tuning_run_records_resumes_and_reports(problem, tmp_path):
    """``controller_tuning.tune`` (what ``jax4wis tune-controller`` runs) on the compiled
    problem: both methods start at the start, Adam's first step is -lr sign(g), the
    summary's best is the history's minimum, a second call resumes, and a folder made
    with another setup is refused."""
    import dataclasses
    import json
    import os

    with jax.enable_x64(True):
        out = str(tmp_path / "run")
        kw = dict(budget_s=None, lr=0.05, progress=False, log=lambda *a: None, problem=problem)
        s = tune_controller.tune(out, SETUP, tune_controller.METHODS, steps=2, trials=3, **kw)
        hist = {m: rundir.read_jsonl(os.path.join(out, m, "history.jsonl")) for m in tune_controller.METHODS}
        assert [len(hist[m]) for m in tune_controller.METHODS] == [2, 3]
        x0 = np.log(problem.x0)
        j0, _, g0 = problem.value_and_grad(x0)
        for m in tune_controller.METHODS:
            assert hist[m][0]["J"] == pytest.approx(j0, rel=1e-9)
            assert s["methods"][m]["best"]["train"]["J"] == min(r["J"] for r in hist[m])
        th1 = np.log([hist["gradient"][1]["theta"][k] for k in ct.PARAM_NAMES])
        np.testing.assert_allclose(th1 - x0, -0.05 * np.sign(g0), rtol=1e-3)
        assert s["start"]["held_out"]["J"] == pytest.approx(problem.forward(x0, "held_out")[0])
        for f in ("summary.json", "tuning.png", "report.md", "setup.json", "scenarios.json"):
            assert os.path.getsize(os.path.join(out, f)) > 0
        with open(os.path.join(out, "summary.json")) as f:
            assert json.load(f)["methods"]["bayes"]["evaluations"] == 3
        # resume: more steps and trials continue the same runs (earlier rows untouched)
        tune_controller.tune(out, SETUP, tune_controller.METHODS, steps=3, trials=4, **kw)
        for m, n in (("gradient", 3), ("bayes", 4)):
            h2 = rundir.read_jsonl(os.path.join(out, m, "history.jsonl"))
            assert len(h2) == n and h2[:n - 1] == hist[m]
        with pytest.raises(ValueError, match="another setup"):
            tune_controller.tune(out, dataclasses.replace(SETUP, seconds=0.4), tune_controller.METHODS, steps=1,
                    trials=1, **{**kw, "problem": None})


def test_cli_refuses_bad_numbers_in_one_line(tmp_path, capsys):
    from jax4wis.apps import cli

    out = tmp_path / "run"
    assert cli.main(["tune-controller", "--out", str(out), "--range-factor", "0.5"]) == 2
    err = capsys.readouterr().err
    assert "range-factor" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    assert cli.main(["tune-controller", "--out", str(out), "--steps", "0"]) == 2


class _Quadratic:
    """A stand-in for ``controller_tuning.Problem`` (no closed loop): J = |theta - t|^2,
    not finite where theta[0] > 0.12 (log units), to exercise the gradient loop."""

    def __init__(self):
        self.x0 = np.ones(8)
        self.lo, self.hi = ct.log_bounds(self.x0, 10.0)
        self.target = np.full(8, 0.5)
        self.calls = 0

    def prepare(self, kind):
        pass

    def value_and_grad(self, theta):
        self.calls += 1
        aux = {k: np.zeros(1) for k in tune_controller._TERMS} | {"qp_failures": np.zeros(1)}
        if theta[0] > 0.12:
            return float("nan"), aux, np.full(8, np.nan)
        return float(np.sum((theta - self.target) ** 2)), aux, 2 * (theta - self.target)


def test_gradient_loop_steps_back_from_non_finite_points(tmp_path):
    hist = tune_controller.run_gradient(_Quadratic(), str(tmp_path), steps=8, budget_s=None, lr=0.05,
                           progress=False)
    bad = [i for i, r in enumerate(hist) if not r["finite"]]
    assert bad, "the NaN region was never reached"
    i = bad[0]
    before, after = hist[i - 1]["theta"]["q_phi"], hist[i + 1]["theta"]["q_phi"]
    failed = hist[i]["theta"]["q_phi"]
    assert np.log(after) == pytest.approx(0.5 * (np.log(before) + np.log(failed)))
    assert hist[i + 1]["lr"] == pytest.approx(0.5 * hist[i]["lr"])
    assert all(np.log(r["theta"]["q_phi"]) <= 0.12 for r in hist if r["finite"])


def test_gradient_loop_resume_equals_an_uninterrupted_run(tmp_path):
    """3 steps, a crash after a row was written but before its state (a torn extra row),
    then a resume to 6: the same rows as 6 steps in one go (Adam's moments restored)."""
    import os

    q = _Quadratic()
    q.target = np.full(8, -0.4)   # stay in the finite region
    whole = tune_controller.run_gradient(q, str(tmp_path / "a"), 6, None, 0.05, progress=False)
    part = tmp_path / "b"
    tune_controller.run_gradient(q, str(part), 3, None, 0.05, progress=False)
    with open(os.path.join(part, "history.jsonl"), "a") as f:
        f.write('{"step": 3, "theta": {}, "finite": true, "J": 0.0, "elapsed_s": 1.0}\n')
    resumed = tune_controller.run_gradient(q, str(part), 6, None, 0.05, progress=False)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "elapsed_s"} for r in rows]  # noqa: E731
    assert strip(resumed) == strip(whole)
    with pytest.raises(ValueError, match="--lr"):
        tune_controller.run_gradient(q, str(part), 7, None, 0.1, progress=False)
