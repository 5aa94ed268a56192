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
    _load("mpc_weights").main(["--out", str(tmp_path), "--seconds", "0.3", "--mu-low", "0.85",
                               "--scenes", "1"])
    assert (tmp_path / "mpc-weights.png").stat().st_size > 0
    d = json.loads((tmp_path / "mpc-weights.json").read_text())
    assert {r["setting"] for r in d["runs"]} == {"paper", "paper-0.01", "tuned", "tuned-no-toe"}
    assert len(d["runs"]) == 8 and d["command"].endswith("--scenes 1")
    assert d["summary"]["paper"]["random"]["scenes"] == 1


@pytest.mark.parametrize("args", [["--seconds", "0"], ["--mu-low", "nan"], ["--scenes", "-1"]])
def test_mpc_weights_refuses_bad_input(tmp_path, args):
    with pytest.raises(SystemExit) as e:
        _load("mpc_weights").main(["--out", str(tmp_path), *args])
    assert e.value.code == 2


def test_estimator_options_writes_table_and_json(tmp_path):
    names = ["oracle/mu-estimated"]   # one compiled loop (each setting is one)
    _load("estimator_options").main(["--out", str(tmp_path), "--seconds", "0.3", "--scenes",
                                     "2", "--settings", *names])
    d = json.loads((tmp_path / "estimator-options.json").read_text())
    assert list(d["summary"]) == names and all(len(d["runs"][n]) == 3 for n in names)
    assert d["settings"]["oracle/mu-estimated"]["mu_mode"] == "estimated"
    table = (tmp_path / "estimator-options.md").read_text()
    assert all(f"| {n} |" in table for n in names)


@pytest.mark.parametrize("args", [["--seconds", "0"], ["--scenes", "-1"],
                                  ["--settings", "lstm/kalman"]])
def test_estimator_options_refuses_bad_input(tmp_path, args):
    with pytest.raises(SystemExit) as e:
        _load("estimator_options").main(["--out", str(tmp_path), *args])
    assert e.value.code == 2
