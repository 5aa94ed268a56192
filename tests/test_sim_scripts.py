"""The thin scripts in sim/ run and write what they promise (short runs)."""

import importlib.util
import json
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, "sim", f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_mpc_weights_writes_figure_and_metrics(tmp_path):
    _load("mpc_weights").main(["--out", str(tmp_path), "--seconds", "0.3", "--mu-low", "0.85"])
    assert (tmp_path / "mpc-weights.png").stat().st_size > 0
    d = json.loads((tmp_path / "mpc-weights.json").read_text())
    assert {r["weights"] for r in d["runs"]} == {"paper (Q=1, R=1000)", "tuned (Q=50, R=1)"}
    assert d["command"].endswith("--mu-low 0.85")
    assert all(v > 0 for v in d["reference_peak_lateral_acceleration_m_s2"].values())


@pytest.mark.parametrize("args", [["--seconds", "0"], ["--mu-low", "nan"]])
def test_mpc_weights_refuses_bad_input(tmp_path, args):
    with pytest.raises(SystemExit) as e:
        _load("mpc_weights").main(["--out", str(tmp_path), *args])
    assert e.value.code == 2
