"""Command line: one-line errors with exit code 2, atomic outputs, real runs."""

import json
import os

import numpy as np
import pytest

from jax4wis.apps import cli


def _run(capsys, *argv):
    code = cli.main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("argv,needle", [
    (["open-loop", "--manoeuvre", "slalom"], "valid: step, ramp, sine-dwell"),
    (["open-loop", "--manoeuvre", "step", "--speed-kmh", "0"], "speed must be in (0, 250] km/h"),
    (["open-loop", "--manoeuvre", "step", "--speed-kmh", "-10"], "speed must be in (0, 250] km/h"),
    (["open-loop", "--manoeuvre", "step", "--seconds", "0"], "duration must be in (0, 3600] s"),
    (["open-loop", "--manoeuvre", "step", "--mu", "0"], "friction must be in (0, 1.5]"),
    (["open-loop", "--manoeuvre", "step", "--mu", "1.6"], "friction must be in (0, 1.5]"),
    (["open-loop", "--manoeuvre", "step", "--patch", "0.2,50,10"], "X1 must be beyond"),
    (["open-loop", "--manoeuvre", "step", "--amplitude-deg", "nan"], "must be finite"),
    (["open-loop", "--manoeuvre", "step", "--torque-amp", "inf"], "must be finite"),
    (["open-loop", "--manoeuvre", "step", "--amplitude-deg", "120"], "within +-90 deg"),
    (["generate", "--scenarios", "0", "--seconds", "1"], "must be >= 1"),
    (["generate", "--scenarios", "2", "--seconds", "-1"], "duration must be in (0, 3600] s"),
    (["generate", "--scenarios", "2", "--seconds", "1", "--rate-hz", "300"], "divide"),
    (["simulate", "--seconds", "0.004"], "shorter than two control steps"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(capsys, tmp_path, argv, needle):
    out = tmp_path / "out"
    code, stdout, err = _run(capsys, *argv, "--out", str(out))
    assert code == 2
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and not out.exists()


def test_output_folder_with_data_is_refused_unless_overwrite(capsys, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    argv = ["generate", "--scenarios", "2", "--seconds", "0.5", "--rate-hz", "100",
            "--no-progress", "--chunk", "4", "--out", str(out)]
    code, _, err = _run(capsys, *argv)
    assert code == 2 and "--overwrite" in err and len(err.strip().splitlines()) == 1
    assert (out / "keep.txt").read_text() == "precious"
    # --overwrite replaces only a folder jax4wis wrote
    code, _, err = _run(capsys, *argv, "--overwrite")
    assert code == 2 and "not written by jax4wis" in err
    assert (out / "keep.txt").read_text() == "precious"
    (out / "keep.txt").unlink()
    code, stdout, _ = _run(capsys, *argv)
    assert code == 0 and "2 scenarios" in stdout
    code, stdout, _ = _run(capsys, *argv, "--overwrite")
    assert code == 0 and "2 scenarios" in stdout
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["scenarios_written"] == 2
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp")]


def test_failure_midway_leaves_no_output(capsys, tmp_path, monkeypatch):
    from jax4wis.apps import plots

    def broken(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(plots, "open_loop", broken)
    out = tmp_path / "out"
    code, _, err = _run(capsys, "open-loop", "--manoeuvre", "step", "--seconds", "0.5",
                        "--out", str(out))
    assert code == 1 and "disk full" in err and len(err.strip().splitlines()) == 1
    assert not out.exists() and os.listdir(tmp_path) == []


def test_open_loop_writes_trajectory_and_plots(capsys, tmp_path):
    out = tmp_path / "ol"
    code, stdout, _ = _run(capsys, "open-loop", "--manoeuvre", "single-lane-change",
                           "--speed-kmh", "80", "--mu", "0.85", "--seconds", "4",
                           "--patch", "0.2,30,60", "--out", str(out))
    assert code == 0, stdout
    assert {"trajectory.npz", "overview.png", "wheels.png", "path.png", "config.json"} <= set(
        os.listdir(out))
    tr = np.load(out / "trajectory.npz")
    assert tr["t_s"].shape == (400,) and tr["out_fy"].shape == (400, 4)
    assert np.abs(tr["state_y"]).max() > 0.5  # it changed lane
    mu = tr["out_mu"]
    assert mu.min() < 0.21 and mu.max() > 0.84  # it drove over the patch


def test_help_explains_itself(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["generate", "--help"])
    assert e.value.code == 0
    assert "Same seed, same bytes" in capsys.readouterr().out


def test_simulate_bad_patch_is_refused(capsys, tmp_path):
    code, _, err = _run(capsys, "simulate", "--patch", "80", "40", "--out", str(tmp_path / "o"))
    assert code == 2 and "must be beyond" in err and not (tmp_path / "o").exists()
    code, _, err = _run(capsys, "simulate", "--controller", "rws", "--out", str(tmp_path / "o"))
    assert code == 2 and "invalid choice" in err


@pytest.mark.parametrize("extra", [[], ["--scenarios", "2"]])
def test_simulate_writes_results_with_the_design_keys(capsys, tmp_path, extra):
    out = tmp_path / "sim"
    code, stdout, _ = _run(capsys, "simulate", "--seconds", "0.5", "--weights", "tuned",
                           *extra, "--out", str(out))
    assert code == 0, stdout
    res = json.loads((out / "results.json").read_text())
    keys = {"max_departure_m", "departure_ratio", "min_obstacle_clearance_m", "collision",
            "left_road", "phase_area_rad2_s", "rmse_fx_N", "rmse_fy_N",
            "qp_not_converged_steps", "slack_active_steps"}
    assert len(res["runs"]) == (2 if extra else 1)
    assert keys <= set(res["runs"][0]["metrics"])
    assert res["config"]["controller"] == "4wisd-dyc"
    pngs = {"sweep.png"} if extra else {"path.png", "controls.png", "phase.png"}
    assert pngs <= set(os.listdir(out))


def test_simulate_with_each_estimator_and_noise(capsys, tmp_path):
    """The EKF and the shipped LSTM plug into simulate; noise is recorded in the config."""
    for est in ("ekf", "lstm"):
        out = tmp_path / est
        code, stdout, err = _run(capsys, "simulate", "--estimator", est, "--noise-case", "1",
                                 "--seconds", "0.3", "--weights", "tuned", "--out", str(out))
        assert code == 0, err
        res = json.loads((out / "results.json").read_text())
        assert res["config"]["estimator"] == est and res["config"]["noise_case"] == 1
        assert (out / "forces.png").exists()
        m = res["runs"][0]["metrics"]
        assert set(m["rmse_fy_N"]) == {"FL", "FR", "RL", "RR"}


def test_missing_or_corrupt_lstm_is_one_clear_line(capsys, tmp_path):
    code, _, err = _run(capsys, "simulate", "--estimator", "lstm", "--lstm", str(tmp_path / "no"),
                        "--out", str(tmp_path / "o"))
    assert code == 2 and "--lstm" in err and len(err.strip().splitlines()) == 1, err
    bad = tmp_path / "bad"
    bad.mkdir()
    from jax4wis import lstm
    src = lstm.DEFAULT_WEIGHTS
    (bad / "config.json").write_text(open(os.path.join(src, "config.json")).read())
    (bad / "weights.msgpack").write_bytes(b"\x00garbage")
    code, _, err = _run(capsys, "simulate", "--estimator", "lstm", "--lstm", str(bad),
                        "--out", str(tmp_path / "o"))
    assert code == 2 and "weights.msgpack" in err and "Traceback" not in err, err
    assert not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "held_out"
    assert cli.main(["generate", "--scenarios", "3", "--seconds", "2", "--rate-hz", "100",
                     "--seed", "5", "--chunk", "3", "--no-progress", "--out", str(out)]) == 0
    return str(out)


def test_evaluate_prints_table_iii_and_its_ekf_rmse_is_rederived(capsys, tmp_path, held_out):
    import jax
    import jax.numpy as jnp

    from jax4wis import ekf, sensors
    from jax4wis.params import VehicleParams

    code, stdout, err = _run(capsys, "evaluate", "--data", held_out, "--out",
                             str(tmp_path / "ev"))
    assert code == 0, err
    rows = [ln.split()[0] + " " + ln.split()[1] for ln in stdout.splitlines()[2:]]
    assert rows == ["EKF (ours)", "LSTM (ours)", "EKF (paper)", "LSTM (paper)"]
    res = json.loads((tmp_path / "ev" / "evaluation.json").read_text())["results"]
    # the EKF's numbers again, from ekf.run on the raw arrays
    sens = np.load(os.path.join(held_out, "shard_00000.sensors.npy"))
    truth = np.load(os.path.join(held_out, "shard_00000.truth.npy"))
    forces = np.load(os.path.join(held_out, "shard_00000.forces.npy"))
    cols = list(sensors.GROUPS["truth"])
    u = truth[:, :, [cols.index(f"steer_{w}") for w in "FL FR RL RR".split()]
              + [cols.index(f"torque_{w}") for w in "FL FR RL RR".split()]]
    names = list(sensors.CHANNELS)
    y = sens[:, :, [names.index(c) for c in ("vx", "vy", "ax", "ay", "yaw_rate", "omega_FL",
                                              "omega_FR", "omega_RL", "omega_RR")]]
    run = jax.vmap(lambda yy, uu: ekf.run(VehicleParams(), ekf.EKFConfig(), yy, uu, 0.01)[1])
    xs = np.asarray(run(jnp.asarray(y), jnp.asarray(u)), np.float64)
    rmse = np.sqrt(np.mean((xs[:, :, 7:15] - forces) ** 2, axis=(0, 1)))
    got = [res["ekf"]["rmse_fx_N"][w] for w in ("FL", "FR", "RL", "RR")] + [
        res["ekf"]["rmse_fy_N"][w] for w in ("FL", "FR", "RL", "RR")]
    np.testing.assert_allclose(got, rmse, rtol=1e-4)
    code, _, err = _run(capsys, "evaluate", "--data", held_out, "--estimators", "ukf")
    assert code == 2 and "--estimators" in err


def test_a_run_that_goes_non_finite_exits_1_with_its_results(capsys, tmp_path, monkeypatch):
    """A non-finite run is recorded (metrics null) and the command exits 1, not 0."""
    import jax.numpy as jnp

    from jax4wis import closed_loop

    real = closed_loop.simulate

    def nan_y(*a, **k):
        c, log = real(*a, **k)
        return c, log._replace(y=log.y * jnp.nan)
    monkeypatch.setattr(closed_loop, "simulate", nan_y)
    out = tmp_path / "o"
    code, _, err = _run(capsys, "simulate", "--seconds", "0.1", "--out", str(out))
    assert code == 1 and "non-finite" in err and len(err.strip().splitlines()) == 1, err
    res = json.loads((out / "results.json").read_text())
    assert res["runs"][0]["metrics"] is None


def test_simulate_defaults_are_reproduces():
    """The first command a user tries runs the loop every reproduce run uses."""
    from jax4wis import mpc
    from jax4wis.apps import reproduce

    a = cli._build_parser().parse_args(["simulate", "--out", "x"])
    weights, cfg = cli.simulate_config(a)
    assert weights == reproduce.WEIGHTS == mpc.MPCWeights()
    assert cfg == reproduce.loop_config("4wisd-dyc", "oracle", False)
    assert cfg.mpc.dt_pred == 0.05
    a = cli._build_parser().parse_args(["simulate", "--out", "x", "--weights", "tuned",
                                        "--mu-mode", "nominal", "--keep-running-off-road"])
    weights, cfg = cli.simulate_config(a)
    assert weights == mpc.TUNED and cfg.dyc.mu_mode == "nominal"
    assert cfg.mpc.dt_pred == cfg.mpc.dt and not cfg.stop_off_road


def test_reproduce_compile_cache_setting(tmp_path, monkeypatch):
    import jax

    before = jax.config.jax_compilation_cache_dir
    try:
        cli._compile_cache(str(tmp_path))
        assert jax.config.jax_compilation_cache_dir == str(tmp_path)
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "env"))
        cli._compile_cache(None)
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "env")
        cli._compile_cache("none")   # off
        assert jax.config.jax_compilation_cache_dir is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
