"""The starting-point scripts in train/ and sim/ run at tiny sizes and write what they
promise (files, finite numbers, the requested sweep lengths, a gradient that finite
differences confirm)."""

import importlib.util
import json
import math
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: relative agreement asked of grad . d against the central difference along d: the 2 %
#: that the whole-loop gradient check of tests/test_diff_loop.py asks (float64, QPs to
#: 1e-8, as here). Measured with the script's defaults at 0.1, 0.2 and 1 s: 2e-7, 6e-5
#: (another direction) and 1e-6, so 2 % leaves room for other platforms' rounding
FD_RTOL = 0.02


def _load(folder, name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, folder, f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _finite(values):
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


@pytest.mark.parametrize("folder, name", [("train", "pipeline"), ("sim", "friction_sweep"),
                                          ("sim", "mass_sweep"), ("sim", "loop_gradient")])
def test_help_names_the_command(folder, name, capsys):
    with pytest.raises(SystemExit) as e:
        _load(folder, name).main(["--help"])
    assert e.value.code == 0
    assert f"python {folder}/{name}.py" in capsys.readouterr().out


def test_friction_sweep(tmp_path):
    _load("sim", "friction_sweep").main(["--n", "3", "--seconds", "0.3", "--out", str(tmp_path)])
    d = json.loads((tmp_path / "friction-sweep.json").read_text())
    assert [r["mu_low"] for r in d["runs"]] == pytest.approx([0.1, 0.475, 0.85])
    for r in d["runs"]:
        assert _finite([r["max_departure_m"], r["min_obstacle_clearance_m"]])
        assert isinstance(r["left_road"], bool) and isinstance(r["collision"], bool)
    assert (tmp_path / "friction-sweep.png").stat().st_size > 0


def test_mass_sweep(tmp_path):
    _load("sim", "mass_sweep").main(["--n", "2", "--seconds", "0.3", "--out", str(tmp_path)])
    d = json.loads((tmp_path / "mass-sweep.json").read_text())
    runs = d["runs"]
    m0 = d["nominal_mass_kg"]
    assert [r["mass_kg"] for r in runs] == pytest.approx([0.8 * m0, 1.4 * m0])
    assert all(_finite([r["max_departure_m"], r["peak_yaw_rate_deg_s"]]) for r in runs)
    # only the mass was batched: iz is held, the sprung mass follows the total
    assert runs[0]["iz_kg_m2"] == runs[1]["iz_kg_m2"]
    assert runs[1]["m_sprung_kg"] - runs[0]["m_sprung_kg"] == pytest.approx(0.6 * m0)
    assert (tmp_path / "mass-sweep.png").stat().st_size > 0


def test_loop_gradient_agrees_with_finite_differences(tmp_path):
    _load("sim", "loop_gradient").main(["--seconds", "0.15", "--out", str(tmp_path)])
    d = json.loads((tmp_path / "loop-gradient.json").read_text())
    assert _finite([d["J_m2"], *d["gradient"].values()]) and d["qp_failures"] == 0
    c = d["check"]
    assert abs(c["central_difference_m2"]) > 0   # the weights matter over this horizon
    assert c["grad_dot_direction_m2"] == pytest.approx(c["central_difference_m2"], rel=FD_RTOL)


def test_pipeline_trains_evaluates_and_resumes(tmp_path):
    # one held-out run, like the one validation run of 4 (val_fraction 0.2): evaluation
    # then reuses the compiled validation forward pass (same shapes)
    argv = ["--scenarios", "4", "--held-out", "1", "--seconds", "1", "--controllers",
            "4wisd-dyc", "--epochs", "1", "--sequence-length", "20", "--batch", "4",
            "--hidden", "8", "--out", str(tmp_path)]
    mod = _load("train", "pipeline")
    mod.main(argv)
    d = json.loads((tmp_path / "pipeline.json").read_text())
    assert d["training"]["finished"] and d["config"]["train_config"]["max_epochs"] == 1
    for name in ("lstm", "ekf"):
        r = d["rmse"][name]
        assert r["scenarios"] == 1
        assert set(r["rmse_fy_N"]) == {"FL", "FR", "RL", "RR"}
        assert _finite([*r["rmse_fx_N"].values(), *r["rmse_fy_N"].values()])
    assert (tmp_path / "pipeline.png").stat().st_size > 0
    # a rerun reuses both data sets and returns the finished run, training nothing more
    stamp = (tmp_path / "data" / "metadata.json").stat().st_mtime_ns
    again = mod.main(argv)
    assert (tmp_path / "data" / "metadata.json").stat().st_mtime_ns == stamp
    assert again["training"]["iterations"] == d["training"]["iterations"]
    assert again["rmse"] == d["rmse"]
