"""``jax4wis reproduce`` end to end (tiny), determinism, metrics re-derived from the saved
trajectories, and the sweep sharded over two processes of four host devices equal to one
device."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jax4wis import metrics
from jax4wis.apps import cli, reproduce

TINY = reproduce.ReproduceConfig(seconds=0.3, sweep=2, pretrained=True,
                                 controllers=("4wisd-dyc",), estimators=("oracle", "lstm"))


def _three_lstms(cfg, out_dir, progress, log):
    """The LSTM stage with three networks (the shipped one scaled by 1, 0.9 and 1.1)
    instead of three trainings: what reproduce does with lstm_seeds=3, minus training."""
    import jax

    from jax4wis import lstm

    est = lstm.load(lstm.DEFAULT_WEIGHTS)[0]
    ests = [jax.tree.map(lambda v, f=f: v * f, est) for f in (1.0, 0.9, 1.1)]
    return ests, {"source": "shipped, scaled (a test)", "seeds": [0, 1, 2]}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny study with three LSTMs (every test of this module sees the patch)."""
    mp = pytest.MonkeyPatch()
    mp.setattr(reproduce, "_lstm", _three_lstms)
    out = tmp_path_factory.mktemp("rep") / "a"
    reproduce.run(str(out), TINY, progress=False, log=lambda m: None)
    yield out
    mp.undo()


def test_every_lstm_runs_and_the_tables_show_the_median_one(tiny):
    res = json.loads((tiny / "results.json").read_text())
    per = res["lstm_seeds"]["per_seed"]
    assert len(per) == 3 and len({p["paper_scene"]["max_departure_m"] for p in per}) == 3
    rep = res["lstm"]["representative"]
    deps = [p["paper_scene"]["max_departure_m"] for p in per]
    assert deps[rep] == sorted(deps)[1]
    assert res["paper_scene"]["4wisd-dyc/lstm"] == per[rep]["paper_scene"]
    assert res["noise_cases"]["lstm"] == per[rep]["noise_cases"]
    assert res["lstm_seeds"]["over_seeds"]["paper_scene"]["max_departure_m"]["median"] == deps[rep]
    text = (tiny / "report.md").read_text()
    assert "The LSTM over 3 training seeds (median [min-max])" in text
    # each network also ran the paper scene with the paper's open-loop side-slip (same
    # batch, same noise draw): the observer rows are the runs above, the integration
    # rows another estimate (bit-identical if the scenario's scale had no effect)
    side = res["sideslip_lstm"]
    assert len(side["per_seed"]) == 3
    for p, sd in zip(per, side["per_seed"]):
        assert sd["observer"]["case0"] == p["paper_scene"]
        assert sd["observer"]["case1"] == p["noise_cases"]["case1"]["metrics"]
        for case in ("case0", "case1"):
            assert (sd["integrate"][case]["max_beta_error_deg"]
                    != sd["observer"][case]["max_beta_error_deg"])
    o = side["over_seeds"]["integrate"]["case0"]["max_beta_error_deg"]
    assert o["median"] == sorted(sd["integrate"]["case0"]["max_beta_error_deg"]
                                 for sd in side["per_seed"])[1]
    assert "Side-slip estimate, paper scene, LSTM forces (median [min-max] of 3)" in text


def test_tiny_reproduce_writes_everything(tiny):
    names = set(os.listdir(tiny))
    assert {"results.json", "report.md", "trajectories.npz", "timings.json",
            "fig09_lstm_forces.png", "fig12_paths.png", "fig16_noise_relative_error.png",
            "fig17_noise_paths.png", "sweep_departure.png", "sweep_rates.png"} <= names
    res = json.loads((tiny / "results.json").read_text())
    assert set(res["paper_scene"]) == {"4wisd-dyc/oracle", "4wisd-dyc/lstm"}
    assert set(res["noise_cases"]["lstm"]) == {"case1", "case2"}
    assert res["sweep"]["4wisd-dyc/lstm"]["summary"]["runs"] == 2
    assert {"feasible", "mu_ahead"} <= set(res["sweep"]["4wisd-dyc/lstm"]["runs"][0]["feasibility"])
    assert "Table III" in (tiny / "report.md").read_text()


def test_cli_refuses_bad_input(capsys, tmp_path):
    assert cli.main(["reproduce", "--sweep", "-1", "--out", str(tmp_path / "o")]) == 2
    assert "--sweep" in capsys.readouterr().err and not (tmp_path / "o").exists()
    o = str(tmp_path / "o")
    assert cli.main(["reproduce", "--coordinator", "localhost:1", "--out", o]) == 2
    assert "go together" in capsys.readouterr().err
    assert cli.main(["reproduce", "--coordinator", "localhost:1", "--num-processes", "2",
                     "--process-id", "2", "--out", o]) == 2
    assert "--process-id" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_same_seed_same_results(tiny, tmp_path):
    reproduce.run(str(tmp_path), TINY, progress=False, log=lambda m: None)
    assert (tmp_path / "results.json").read_bytes() == (tiny / "results.json").read_bytes()


def test_the_loop_in_pieces_is_the_loop_in_one(tiny, monkeypatch):
    """Pieces of 12 steps (30 = 12 + 12 + 6 of a third, cut) give the tiny study's
    one-piece oracle run on the paper scene bit for bit."""
    monkeypatch.setattr(reproduce, "CHUNK_STEPS", 12)
    scens = [reproduce.paper_scene(0, 0.0)] + [reproduce._scenario(sp) for sp in
                                                reproduce.sweep_specs(TINY.sweep, 0)]
    lg = reproduce.run_batch("4wisd-dyc", "oracle", scens, 30)   # the study's batch
    z = np.load(tiny / "trajectories.npz")
    for field in ("x", "y", "r", "delta", "fy", "qp_iterations"):
        np.testing.assert_array_equal(getattr(lg, field)[0], z[f"4wisd-dyc/oracle:{field}"])


def test_two_metrics_rederived_from_saved_trajectories(tiny):
    res = json.loads((tiny / "results.json").read_text())
    z = np.load(tiny / "trajectories.npz")
    x, y = z["4wisd-dyc/lstm:x"].astype(np.float64), z["4wisd-dyc/lstm:y"].astype(np.float64)
    scen = reproduce.paper_scene()
    x_ref, y_ref = metrics.reference_path(scen.scene, float(scen.speed), TINY.seconds)
    dep = np.max(np.abs(y - np.interp(x, x_ref, y_ref)))
    m = res["paper_scene"]["4wisd-dyc/lstm"]
    np.testing.assert_allclose(m["max_departure_m"], dep, rtol=1e-9)
    fy, fy_hat = z["4wisd-dyc/lstm:fy"], z["4wisd-dyc/lstm:fy_hat"]
    rmse = np.sqrt(np.mean((fy.astype(np.float64) - fy_hat) ** 2, axis=0))
    np.testing.assert_allclose([m["rmse_fy_N"][w] for w in ("FL", "FR", "RL", "RR")], rmse,
                               rtol=1e-6)


_MULTIHOST = """
import sys
import numpy as np, jax
pid = int(sys.argv[1])
jax.distributed.initialize({addr!r}, num_processes=2, process_id=pid)
assert len(jax.devices()) == 8 and len(jax.local_devices()) == 4, jax.devices()
from jax4wis import lstm, sharding
from jax4wis.apps import reproduce
est, _ = lstm.load(lstm.DEFAULT_WEIGHTS)
if pid == 1:  # a process whose own weights differ is overruled by process 0's
    est = jax.tree.map(lambda v: v + 1.0, est)
est = sharding.sync_from_first_process(est)
lg = reproduce.run_batch("4wisd-dyc", "lstm", {scens}, 30, True, est)
if pid == 0:
    np.save({out!r}, np.stack([lg.y, lg.r], -1))
"""


def _lstm_batch():
    """The LSTM batch of the tiny study: paper scene at three noise gains, two sweep runs,
    the paper scene with eq. 21-22 side-slip clean and noisy (7 scenarios: padded to 8
    over 8 devices; the one-device reference is the tiny study's own program)."""
    return ("[reproduce.paper_scene(0, g) for g in (0.0, 1.0, 2 ** 0.5)] + "
            "[reproduce._scenario(s, 1.0) for s in reproduce.sweep_specs(2, 0)] + "
            "[reproduce.integration_scene(0, g) for g in (0.0, 1.0)]")


def test_sharded_over_two_processes_of_four_devices_equals_one_device(tmp_path):
    """Two processes under jax.distributed (gloo on CPU), each with
    --xla_force_host_platform_device_count=4: the batch is sharded over all 8 devices,
    the LSTM weights are process 0's on both, and the gathered result equals one device."""
    import socket

    from jax4wis import lstm

    with socket.socket() as sk:
        sk.bind(("localhost", 0))
        port = sk.getsockname()[1]
    out = str(tmp_path / "sharded.npy")
    script = _MULTIHOST.format(addr=f"localhost:{port}", scens=_lstm_batch(), out=out)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen([sys.executable, "-c", script, str(k)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for k in (0, 1)]
    try:
        errs = [p.communicate(timeout=300)[1] for p in procs]
    finally:
        for p in procs:
            p.kill()
    for p, e in zip(procs, errs):
        assert p.returncode == 0, e[-3000:]
    est, _ = lstm.load(lstm.DEFAULT_WEIGHTS)
    lg = reproduce.run_batch("4wisd-dyc", "lstm", eval(_lstm_batch()), 30, True, est)
    np.testing.assert_allclose(np.load(out), np.stack([lg.y, lg.r], -1), rtol=1e-5, atol=1e-6)
