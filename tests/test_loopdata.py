"""Closed-loop training data: the datagen format, and rows that are the loop's own."""

import json
import os

import jax
import numpy as np

from jax4wis import closed_loop, datagen, dyc, loopdata, mpc, scenarios, sensors
from jax4wis.params import VehicleParams


def test_closed_loop_data_rows_are_the_loops_readings_and_commands(tmp_path):
    out = str(tmp_path)
    meta = loopdata.generate(out, 2, 0.5, seed=4, controllers=("4wisd-dyc",), chunk=2,
                             progress=False)
    assert meta["scenarios_written"] == 2 and meta["rate_hz"] == 100.0
    assert json.load(open(os.path.join(out, "metadata.json")))["source"] == "closed-loop"
    sens = np.load(os.path.join(out, "shard_00000.sensors.npy"))
    inputs = np.load(os.path.join(out, "shard_00000.inputs.npy"))
    assert sens.shape == (2, 50, len(sensors.CHANNELS)) and inputs.shape == (2, 50, 8)
    # scenario 1 again through closed_loop.simulate: row k = after step k, command of step k
    specs, wspecs = loopdata.sample(2, 4)
    # the table records what was simulated: the scene in float32
    assert np.isclose(meta["scenarios"]["obstacle_x_m"][1], specs[1]["obstacle_x_m"], rtol=1e-6)
    scen = scenarios.from_spec(specs[1], dtype=np.float32)
    w = jax.tree.map(lambda v: np.float32(v), mpc.MPCWeights(
        q_phi=wspecs[1]["q"], q_y=wspecs[1]["q"], r=wspecs[1]["r"]))  # as generate casts
    cfg = closed_loop.LoopConfig(controller="4wisd-dyc", estimator="oracle",
                                 dyc=dyc.DYCConfig(mu_mode="oracle"))
    log = jax.jit(lambda sc, w: closed_loop.simulate(VehicleParams(), w, sc, 50, cfg)[1])(
        scen, w)
    ch = list(sensors.CHANNELS)
    np.testing.assert_allclose(sens[1, :, ch.index("yaw_rate")], np.asarray(log.r), atol=1e-6)
    np.testing.assert_allclose(sens[1, :, ch.index("vx")], np.asarray(log.vx), rtol=1e-6)
    # float32 rounding of the batched run against the single one grows over the steps
    # (the batch takes the compacting QP path, the single run qp.solve: up to 4e-7 rad
    # apart, 7e-5 relative; torques 1.3e-4 relative); a row misaligned by one step is
    # ~1e-3 rad off, its torque a median 1.4 % (up to 34 %)
    np.testing.assert_allclose(inputs[1, :, :4], np.asarray(log.steer_cmd), rtol=1e-4,
                               atol=1e-6)
    np.testing.assert_allclose(inputs[1, :, 4:], np.asarray(log.torque_cmd), rtol=5e-4,
                               atol=1e-3)
    # the format the LSTM's training reads
    loader = datagen.WindowLoader(out, window=25, batch_size=2)
    x, y = next(iter(loader))
    assert x.shape == (2, 25, 5) and y.shape == (2, 25, 8)


def test_study_like_data_run_the_papers_weights_and_the_oracle_planner(tmp_path, monkeypatch):
    """``like="study"``: every run with the paper's MPC weights and the APF planned on the
    scene's true friction map, recorded in the metadata; the default keeps the random
    weights and the nominal-road planner (and its metadata as before). The loop itself
    is replaced by a stub here that records what it was given (the rows' contract is the
    test above's)."""
    seen = []

    def fake(controller, n_steps):
        def run(scen, w):
            seen.append((scen, w))
            b = scen.speed.shape[0]
            return {g: np.zeros((b, n_steps, len(c)), np.float32)
                    for g, c in sensors.GROUPS.items()}
        return run

    monkeypatch.setattr(loopdata, "_batch_fn", fake)
    os.makedirs(tmp_path / "s")
    os.makedirs(tmp_path / "r")
    meta = loopdata.generate(str(tmp_path / "s"), 3, 0.2, seed=4, chunk=3, progress=False,
                             controllers=("4wisd-dyc",), like="study")
    scen, w = seen[-1]
    assert meta["like"] == "study" and meta["scenarios"]["q"] == [1.0] * 3
    np.testing.assert_array_equal(np.asarray(w.r), 1000.0)
    np.testing.assert_array_equal(np.asarray(w.toe), mpc.MPCWeights().toe)
    np.testing.assert_array_equal(np.asarray(scen.scene.plan_road.patch_mu),
                                  np.asarray(scen.road.patch_mu))
    meta = loopdata.generate(str(tmp_path / "r"), 3, 0.2, seed=4, chunk=3, progress=False,
                             controllers=("4wisd-dyc",))
    scen, w = seen[-1]
    assert "like" not in meta and scen.scene.plan_road is None
    assert np.allclose(np.asarray(w.q_y), [s["q"] for s in loopdata.sample(3, 4)[1]])
