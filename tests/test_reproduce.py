"""``jax4wis reproduce`` end to end (tiny), determinism, metrics re-derived from the saved
trajectories, and the sharded sweep on four host devices equal to one device."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jax4wis import cli, metrics, reproduce

TINY = reproduce.ReproduceConfig(seconds=0.3, sweep=2, pretrained=True,
                                 controllers=("4wisd-dyc",), estimators=("oracle", "lstm"))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("rep") / "a"
    reproduce.run(str(out), TINY, progress=False, log=lambda m: None)
    return out


def test_tiny_reproduce_writes_everything(tiny):
    names = set(os.listdir(tiny))
    assert {"results.json", "report.md", "trajectories.npz", "timings.json",
            "fig09_lstm_forces.png", "fig12_paths.png", "fig16_noise_relative_error.png",
            "fig17_noise_paths.png", "sweep_departure.png", "sweep_rates.png"} <= names
    res = json.loads((tiny / "results.json").read_text())
    assert set(res["paper_scene"]) == {"4wisd-dyc/oracle", "4wisd-dyc/lstm"}
    assert set(res["noise_cases"]["lstm"]) == {"case1", "case2"}
    assert res["sweep"]["lstm"]["summary"]["runs"] == 2
    assert "Table III" in (tiny / "report.md").read_text()


def test_cli_refuses_bad_input(capsys, tmp_path):
    assert cli.main(["reproduce", "--sweep", "-1", "--out", str(tmp_path / "o")]) == 2
    assert "--sweep" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_same_seed_same_results(tiny, tmp_path):
    reproduce.run(str(tmp_path), TINY, progress=False, log=lambda m: None)
    assert (tmp_path / "results.json").read_bytes() == (tiny / "results.json").read_bytes()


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


_SHARDED = """
import numpy as np, jax
from jax4wis import reproduce
assert len(jax.devices()) == 4, jax.devices()
specs = reproduce.sweep_specs(4, 0)
lg = reproduce.run_batch("4wisd-dyc", "oracle", [reproduce._scenario(s) for s in specs], 10)
np.save({out!r}, np.stack([lg.y, lg.r], -1))
"""


def test_sharded_batch_on_four_devices_equals_one_device(tmp_path):
    out = str(tmp_path / "sharded.npy")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    subprocess.run([sys.executable, "-c", _SHARDED.format(out=out)], env=env, check=True,
                   timeout=300)
    specs = reproduce.sweep_specs(4, 0)
    lg = reproduce.run_batch("4wisd-dyc", "oracle", [reproduce._scenario(s) for s in specs], 10)
    np.testing.assert_allclose(np.load(out), np.stack([lg.y, lg.r], -1), rtol=1e-5, atol=1e-6)
