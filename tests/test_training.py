"""LSTM training: loss falls, kill + resume == uninterrupted, finished runs are no-ops,
divergence and bad input are refused clearly, evaluate == NumPy RMSE, the script."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest
from flax import serialization

from jax4wis import datagen, lstm, training

SECONDS, RATE, N_SCEN = 4.0, 100.0, 6   # 400 samples per scenario
NET = lstm.LSTMConfig(hidden=12, rate_hz=RATE)
# 5 training scenarios x 8 windows of 50 = 40 windows -> 10 iterations per epoch;
# validation every 3 iterations falls mid-epoch, which exercises resuming inside an epoch
CFG = training.TrainConfig(max_epochs=3, validation_frequency=3, mini_batch_size=4,
                           sequence_length=50, initial_learning_rate=0.01, drop_period=2,
                           drop_factor=0.5, lstm=NET, seed=1)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("lstmdata")
    datagen.generate(str(d), N_SCEN, SECONDS, RATE, seed=11, chunk=N_SCEN, progress=False)
    return str(d)


@pytest.fixture(scope="module")
def full_run(data, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("full"))
    return out, training.train(data, out, CFG, progress=False)


def _rows(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [{k: v for k, v in json.loads(line).items() if k != "wall_s"} for line in f]


def _state_bytes(out):
    with open(os.path.join(out, "state", "state.msgpack"), "rb") as f:
        return f.read()


def test_training_lowers_the_loss_and_writes_its_files(data, full_run):
    out, s = full_run
    assert s["finished"] and s["iterations"] == 30 == s["iterations_total"]
    assert s["train_scenarios"] == 5 and s["val_scenarios"] == 1
    rows = _rows(out)
    assert [r["iteration"] for r in rows] == [3, 6, 9, 12, 15, 18, 21, 24, 27, 30]
    assert [r["lr"] for r in rows] == [0.01] * 6 + [0.005] * 4  # epoch 2 drops (period 2)
    assert rows[-1]["train_loss"] < 0.8 * rows[0]["train_loss"]
    assert s["best_val_loss"] < 0.8 * rows[0]["val_loss"]
    for name in ("learning_curves.png", "summary.json", "split.json", "train_config.json"):
        assert os.path.isfile(os.path.join(out, name))
    est, extra = lstm.load(os.path.join(out, "best"))
    assert extra["iteration"] == s["best_iteration"]
    ev = training.evaluate(est, data, json.load(open(os.path.join(out, "split.json")))["val"])
    assert np.isclose(np.sqrt(np.mean(np.square(list(ev["rmse_N"].values())))),
                      s["best_val_rmse_N"], rtol=1e-5)


def test_resuming_a_finished_run_is_a_no_op(data, full_run):
    out, s = full_run
    before = (_rows(out), _state_bytes(out))
    assert training.train(data, out, CFG, progress=False) == s
    assert (_rows(out), _state_bytes(out)) == before


class _Kill(Exception):
    pass


def test_killed_run_resumes_to_the_same_weights(data, full_run, tmp_path):
    out_full, _ = full_run
    out = str(tmp_path / "run")
    seen = []

    def kill_after_two(row):
        seen.append(row["iteration"])
        if len(seen) == 2:
            raise _Kill
    with pytest.raises(_Kill):
        training.train(data, out, CFG, progress=False, on_validation=kill_after_two)
    # a line logged after the last checkpoint (the kill came later) is dropped on resume
    with open(os.path.join(out, "metrics.jsonl"), "a") as f:
        f.write(json.dumps({"iteration": 99, "orphan": True}) + "\n")
    s = training.train(data, out, CFG, progress=False)
    assert s["finished"] and s["iterations"] == 30
    assert _rows(out) == _rows(out_full)
    assert _state_bytes(out) == _state_bytes(out_full)  # bit-identical params + Adam state


def test_max_seconds_stops_resumably(data, full_run, tmp_path):
    out_full, s_full = full_run
    out = str(tmp_path / "run")
    s = training.train(data, out, CFG, progress=False, max_seconds=0.0)
    assert not s["finished"] and s["stopped"] == "max_seconds" and s["iterations"] == 1
    s = training.train(data, out, CFG, progress=False)
    assert s["finished"] and s["best_val_loss"] == s_full["best_val_loss"]
    assert _rows(out) == _rows(out_full)
    assert _state_bytes(out) == _state_bytes(out_full)


def test_noisy_training_draws_each_iteration_afresh_and_resumes_alike(data, full_run,
                                                                     tmp_path):
    """Table VI noise on the training inputs: it reaches the updates (another loss
    history than the clean run's, validation still clean), and a killed run resumed
    draws the same noise as an uninterrupted one (bit-identical weights); the setting is
    recorded only where set, so clean runs keep their old identity."""
    noisy = dataclasses.replace(CFG, input_noise_case=1)
    assert "input_noise_case" not in CFG.to_json() and noisy.to_json()["input_noise_case"] == 1
    assert training.TrainConfig.from_json(noisy.to_json()) == noisy
    assert training.TrainConfig.from_json(CFG.to_json()) == CFG
    std = training.input_noise_std(NET, 1)
    assert std.shape == (NET.n_in,) and np.all(std > 0)   # every IMU input is noised
    whole, part = str(tmp_path / "whole"), str(tmp_path / "part")
    training.train(data, whole, noisy, progress=False)
    clean = _rows(full_run[0])
    rows = _rows(whole)
    assert [r["iteration"] for r in rows] == [r["iteration"] for r in clean]
    assert all(r["train_loss"] != c["train_loss"] for r, c in zip(rows, clean))

    def kill(row):
        if row["iteration"] == 12:
            raise _Kill
    with pytest.raises(_Kill):
        training.train(data, part, noisy, progress=False, on_validation=kill)
    training.train(data, part, noisy, progress=False)
    assert _rows(part) == rows and _state_bytes(part) == _state_bytes(whole)


def test_resume_with_another_config_is_refused(data, full_run):
    out, _ = full_run
    with pytest.raises(ValueError, match="another config"):
        training.train(data, out, dataclasses.replace(CFG, seed=2), progress=False)


def test_non_finite_loss_stops_with_a_clear_error(data, tmp_path):
    out = str(tmp_path / "run")
    bad = dataclasses.replace(CFG, initial_learning_rate=1e30, gradient_threshold=1e30)
    with pytest.raises(training.TrainingDiverged, match="non-finite"):
        training.train(data, out, bad, progress=False)
    if os.path.isdir(os.path.join(out, "state")):  # whatever was checkpointed is finite
        est = lstm.init(jax.random.key(0), NET)
        tmpl = {"params": est.params, "opt_state": training._tx(1.0).init(est.params),
                "norm": est.norm}
        st = serialization.from_bytes(tmpl, _state_bytes(out))
        assert all(np.isfinite(a).all() for a in jax.tree.leaves(st["params"]))


@pytest.mark.parametrize("kw, match", [
    (dict(max_epochs=0), "max_epochs"), (dict(validation_frequency=2.5), "validation_frequency"),
    (dict(gradient_threshold=-1.0), "gradient_threshold"),
    (dict(initial_learning_rate=float("nan")), "initial_learning_rate"),
    (dict(drop_factor=1.5), "drop_factor"), (dict(mini_batch_size=0), "mini_batch_size"),
    (dict(sequence_length=True), "sequence_length"), (dict(val_fraction=1.0), "val_fraction"),
    (dict(lstm={"hidden": 4}), "LSTMConfig"), (dict(input_noise_case=3), "input_noise_case"),
])
def test_bad_train_config_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(CFG, **kw)


def test_bad_data_refused(data, tmp_path):
    out = str(tmp_path / "run")
    with pytest.raises(ValueError, match="1000 Hz"):
        training.train(data, out, dataclasses.replace(
            CFG, lstm=dataclasses.replace(NET, rate_hz=1000.0)), progress=False)
    with pytest.raises(ValueError, match="fewer than the sequence length"):
        training.train(data, out, dataclasses.replace(CFG, sequence_length=401), progress=False)
    with pytest.raises(ValueError, match="fewer than one mini-batch"):
        training.train(data, out, dataclasses.replace(CFG, sequence_length=400,
                                                      mini_batch_size=8), progress=False)
    with pytest.raises(ValueError, match="not a data set"):
        training.train(str(tmp_path), out, CFG, progress=False)
    est = lstm.init(jax.random.key(0), dataclasses.replace(NET, rate_hz=50.0))
    with pytest.raises(ValueError, match="50 Hz"):
        training.evaluate(est, data)


def test_evaluate_equals_numpy_rmse(data, full_run):
    out, _ = full_run
    est, _ = lstm.load(os.path.join(out, "best"))
    sel = [0, 2, 5]
    ev = training.evaluate(est, data, sel, batch=2)  # 2 batches, the second padded
    with open(os.path.join(data, "metadata.json")) as f:
        meta = json.load(f)
    names = meta["channels"]
    assert len(meta["shards"]) == 1
    sens = np.load(os.path.join(data, "shard_00000.sensors.npy"))[sel]
    forces = np.load(os.path.join(data, "shard_00000.forces.npy"))[sel].astype(np.float64)
    x = sens[..., [names["sensors"].index(c) for c in NET.input_channels]]
    y_hat = np.asarray(jax.jit(lstm.predict)(est, x), np.float64)
    rmse = np.sqrt(np.mean((y_hat - forces) ** 2, axis=(0, 1)))
    for k, w in enumerate(("FL", "FR", "RL", "RR")):
        assert np.isclose(ev["rmse_fx_N"][w], rmse[k], rtol=1e-5)
        assert np.isclose(ev["rmse_fy_N"][w], rmse[4 + k], rtol=1e-5)
    assert ev["scenarios"] == 3 and ev["samples"] == 400 and ev["samples_total"] == 3 * 400
    with pytest.raises(ValueError, match="outside"):
        training.evaluate(est, data, [6])
    # Table VI input noise: keyed by seed and scenario position, so reproducible, and the
    # same scenario gets the same noise whatever else is evaluated with it
    std = training.input_noise_std(NET, 2)
    assert std.shape == (5,) and np.all(std > 0)
    n1 = training.evaluate(est, data, sel, batch=2, noise_case=2, seed=4)
    assert n1 == training.evaluate(est, data, sel, batch=2, noise_case=2, seed=4)
    assert n1["rmse_fy_N"] != ev["rmse_fy_N"]
    a = training.evaluate(est, data, [0, 5], batch=2, noise_case=2, seed=4)["rmse_N"]
    b = training.evaluate(est, data, [5, 0], batch=1, noise_case=2, seed=4)["rmse_N"]
    assert all(np.isclose(a[c], b[c], rtol=1e-6) for c in a)
    with pytest.raises(ValueError, match="noise_case"):
        training.evaluate(est, data, sel, noise_case=3)


def test_paper_config_and_schedule():
    p = training.TrainConfig.paper()
    assert (p.max_epochs, p.validation_frequency, p.gradient_threshold, p.initial_learning_rate,
            p.drop_period, p.drop_factor, p.mini_batch_size, p.sequence_length) == (
        508, 10, 0.886, 0.0039, 162, 0.386, 116, 6553)
    assert p.lstm.rate_hz == 1000.0
    p100 = training.TrainConfig.paper(rate_hz=100.0)
    assert p100.sequence_length == 655 and p100.lstm.rate_hz == 100.0
    assert p.learning_rate(161) == 0.0039 and np.isclose(p.learning_rate(162), 0.0039 * 0.386)
    assert np.isclose(p.learning_rate(324), 0.0039 * 0.386 ** 2)
    assert training.TrainConfig.from_json(json.loads(json.dumps(p.to_json()))) == p


def _script():
    from jax4wis.apps import train
    return train


def test_script_help_and_bad_input(data, tmp_path, capsys):
    mod = _script()
    with pytest.raises(SystemExit) as e:
        mod.main(["--help"])
    assert e.value.code == 0 and "trainNetwork" in capsys.readouterr().out
    for argv, match in [(["--data", str(tmp_path), "--out", "x"], "not a data set"),
                        (["--data", data, "--out", "x", "--epochs", "zero"], "invalid int"),
                        (["--data", data, "--out", "x", "--epochs", "0"], "max_epochs"),
                        (["--data", data, "--out", "x", "--input-noise", "3"],
                         "input_noise_case"),
                        (["--data", data, "--out", "x", "--inputs", "yaw,bogus"], "bogus"),
                        (["--out", "x"], "--data")]:
        assert mod.main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and match in err, err


def test_script_trains(data, tmp_path, capsys):
    out = str(tmp_path / "run")
    argv = ["--data", data, "--out", out, "--epochs", "1", "--batch", "4", "--sequence-length",
            "50", "--hidden", "12", "--seed", "1", "--lr", "0.01", "--validation-frequency",
            "3", "--drop-period", "2", "--drop-factor", "0.5", "--no-progress"]
    assert _script().main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["finished"] and summary["iterations"] == 10
    assert set(summary["val_rmse_fy_N"]) == {"FL", "FR", "RL", "RR"}
    assert os.path.isfile(os.path.join(out, "eval_val.json"))


def test_training_data_parallel_over_host_devices_equals_one_device(data, full_run, tmp_path):
    """``jax4wis train`` in a fresh interpreter with --host-devices 2 splits the CPU into two XLA
    devices and shards every mini-batch over them: the same run as on one device (losses
    to float32 rounding of the summed gradient)."""
    import subprocess
    import sys

    out = str(tmp_path / "dp")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    argv = ["--data", data, "--out", out, "--epochs", "3", "--batch", "4", "--sequence-length",
            "50", "--hidden", "12", "--seed", "1", "--lr", "0.01", "--validation-frequency",
            "3", "--drop-period", "2", "--drop-factor", "0.5", "--no-progress",
            "--host-devices", "2"]
    p = subprocess.run([sys.executable, "-m", "jax4wis.apps.cli", "train", *argv], env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout)["data_parallel_devices"] == 2
    one, two = _rows(full_run[0]), _rows(out)
    assert [r["iteration"] for r in two] == [r["iteration"] for r in one]
    for key in ("train_loss", "val_loss", "val_rmse_N"):
        np.testing.assert_allclose([r[key] for r in two], [r[key] for r in one], rtol=1e-4)


def test_host_cpu_request_keeps_a_set_count_and_a_started_jax(monkeypatch):
    from jax4wis import hostcpu

    # JAX started first: XLA reads its flags once, before "--foo" is set (run alone, this
    # test would otherwise start XLA with an unknown flag, which aborts the process)
    jax.numpy.zeros(1).block_until_ready()
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3")
    assert hostcpu.request(2) == 3
    monkeypatch.setenv("XLA_FLAGS", "--foo")
    assert hostcpu.request(2) is None and os.environ["XLA_FLAGS"] == "--foo"


def test_host_cpu_jit_compiles_at_first_use_with_its_options_and_jits_alike():
    """``hostcpu.jit`` leaves JAX unstarted until first used (the library's modules define
    their compiled steps at import, before a CLI's ``request``), then compiles with the
    CPU options and gives what ``jax.jit`` gives, as a decorator with keywords too."""
    import subprocess
    import sys

    from jax4wis import hostcpu

    code = ("import jax4wis.training, jax4wis.bayesopt.propose, jax4wis.apps.reproduce;"
            "from jax4wis import hostcpu; print(hostcpu._jax_started())")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0 and p.stdout.strip() == "False", p.stderr[-2000:]
    assert hostcpu.compiler_options() == hostcpu.CPU_COMPILER_OPTIONS   # tests run on the CPU

    @hostcpu.jit(static_argnames=("k",))
    def f(x, k):
        return jax.numpy.sin(x) ** k + jax.numpy.cumsum(x)

    x = jax.numpy.linspace(0.0, 3.0, 7)
    np.testing.assert_array_equal(f(x, k=3), jax.jit(f.__wrapped__, static_argnames="k")(x, k=3))
    assert "sine" in f.lower(x, k=2).as_text() and f.__name__ == "f"

def test_reproduce_tunes_then_trains_its_seeds_with_the_configuration_found(
        data, tmp_path, monkeypatch):
    """``reproduce``'s LSTM stage with GP-EI (what the main job runs, on a small space):
    its quasi-random trials (shortened trainings), every seed trained
    with the configuration found at the stage's own length (the learning-rate schedule
    stretched with it) and its own seed, the Fig. 7 analogue written, the tuning
    recorded; here with the extended input set, noisy training inputs and the sequence
    length fixed by the user (out of the space: every trial and seed has it)."""
    import shutil

    from jax4wis import bayesopt as bo
    from jax4wis.apps import reproduce, tune_lstm

    space = bo.Space((bo.Real("initial_learning_rate", 0.003, 0.03, log=True),
                      bo.Integer("max_epochs", 1, 2), bo.Integer("mini_batch_size", 4, 5),
                      bo.Integer("sequence_length", 20, 40)))
    monkeypatch.setitem(tune_lstm.SPACES, "budget", lambda: space)
    out = tmp_path / "rep"
    shutil.copytree(data, out / "lstm-data")      # the stage's data, already made
    n = reproduce.BO_INITIAL   # the GP-EI proposals that follow are bayesopt's (tested there)
    cfg = reproduce.ReproduceConfig(bo_trials=n, lstm_seeds=2, epochs=3, seed=5,
                                    inputs="extended", train_noise=1, sequence_seconds=0.5)
    ests, info = reproduce._lstm(cfg, str(out), False, lambda m: None)
    assert len(ests) == 2 and info["source"] == "tuned" and info["seeds"] == [5, 6]
    trials = bo.load_log(str(out / "lstm-tune" / "trials.jsonl"))[1]
    assert [t.phase for t in trials] == ["initial"] * n
    assert all("sequence_length" not in t.params for t in trials)
    assert info["tuning"]["space"] == "budget, sequence length fixed"
    for t in trials:   # 0.5 s at the loop data's 100 Hz, in every trial's training
        path = out / "lstm-tune" / "trials" / f"{t.index:03d}" / "train_config.json"
        assert json.load(open(path))["train_config"]["sequence_length"] == 50
    assert bo.log_config(str(out / "lstm-tune" / "trials.jsonl")).n_initial == n
    best = min((t for t in trials if t.status == "ok"), key=lambda t: t.value)
    t = info["tuning"]
    assert (t["trials"], t["best_trial"], t["best_val_rmse_N"]) == (n, best.index, best.value)
    assert t["best_params"] == best.params and t["trial_epochs"] == best.params["max_epochs"]
    found = json.load(open(out / "lstm-tune" / "best_config.json"))["train_config"]
    assert found["initial_learning_rate"] == pytest.approx(best.params["initial_learning_rate"])
    # every seed: the configuration found, 3 epochs, its drops stretched by 3 / trial epochs
    want = {**found, "max_epochs": 3,
            "drop_period": max(1, round(found["drop_period"] * 3 / found["max_epochs"]))}
    for k, run in enumerate(("lstm-run", "lstm-run-1")):
        got = json.load(open(out / run / "train_config.json"))["train_config"]
        assert got == {**want, "seed": 5 + k}, run
    assert info["train_config"] == {**want, "seed": "seed + k"} and info["inputs"] == "extended"
    assert found["input_noise_case"] == 1 == info["train_noise_case"]   # trials and seeds
    assert found["sequence_length"] == 50 == info["train_config"]["sequence_length"]
    # the extended input set, in trials and seeds: 20 channels, the commands among them
    assert found["lstm"]["input_channels"] == list(lstm.INPUT_SETS["extended"])
    assert len(ests[1].config.input_channels) == 20
    assert {"steer_cmd_FL", "torque_cmd_RR", "ay"} <= set(ests[1].config.input_channels)
    assert os.path.getsize(out / reproduce.FIG7) > 0 and t["figure"] == reproduce.FIG7


def test_tune_runs_trials_records_failures_and_resumes(data, tmp_path):
    """GP-EI tuning over two hyperparameters with ``jax4wis.apps.tune_lstm``: a mini-batch larger
    than the training windows (40) fails with its reason and the search goes on; the best
    trial's weights and config are kept; running again with the same budget is a no-op."""
    from jax4wis import bayesopt as bo
    from jax4wis.apps import tune_lstm as tune

    space = bo.Space((bo.Real("initial_learning_rate", 0.003, 0.03, log=True),
                      bo.Integer("mini_batch_size", 4, 64)))
    base = dataclasses.replace(CFG, max_epochs=1)
    out = str(tmp_path / "tune")
    s = tune.tune(data, out, 4, space=space, seed=2, progress=False, base=base)
    assert s["trials"] == 4
    trials = bo.load_log(os.path.join(out, "trials.jsonl"))[1]
    for t in trials:
        assert isinstance(t.params["mini_batch_size"], int)
        assert (t.status == "failed") == (t.params["mini_batch_size"] > 40), t
        if t.status == "failed":
            assert "mini-batch" in t.reason or "windows" in t.reason, t.reason
    ok = [t for t in trials if t.status == "ok"]
    assert s["failed"] >= 1 and len(s["failures"]) == s["failed"]  # seed 2 draws a 48
    assert ok and s["best_value_val_rmse_N"] == min(t.value for t in ok)
    best = json.load(open(os.path.join(out, "best_config.json")))
    assert best["train_config"]["mini_batch_size"] == s["best_params"]["mini_batch_size"]
    assert os.path.isfile(os.path.join(out, "bo_progress.png"))
    lstm.load(os.path.join(out, "best"))
    again = tune.tune(data, out, 4, space=space, seed=2, progress=False, base=base)
    assert again == s
    with pytest.raises(ValueError, match="space"):
        tune.tune(data, out, 1, space="huge")
