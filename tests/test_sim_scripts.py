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


def test_lstm_heldout_runs_every_network_of_each_folder(tmp_path):
    """Two copies of the shipped LSTM in a reproduce-like folder: both run, in seed order,
    on the same held-out scenes, so their numbers agree and the range over networks is
    one point; the JSON and the table are written."""
    import shutil

    from jax4wis import lstm

    folder = tmp_path / "rep"
    for run in ("lstm-run", "lstm-run-1"):
        shutil.copytree(lstm.DEFAULT_WEIGHTS, folder / run / "best")
    mod = _load("lstm_heldout")
    assert [n for n, _ in mod.networks(str(folder))] == ["lstm-run", "lstm-run-1"]
    res = mod.main(["--runs", f"shipped={folder}", "--scenes", "2", "--seconds", "0.3",
                    "--out", str(tmp_path / "out")])
    r = res["runs"]["shipped"]
    a, b = r["networks"]
    assert a["scenes"] == res["feasible_scenes"] >= 1 and a["failed_runs"] == 0
    for k in mod.KEYS:
        assert a[k] == b[k] and r["over_networks"][k]["range"] == [a[k], a[k]]
    assert json.loads((tmp_path / "out" / "lstm-heldout-case1.json").read_text())[
        "stream"] == mod.STREAM
    assert "| shipped | 2 |" in (tmp_path / "out" / "lstm-heldout-case1.md").read_text()


@pytest.mark.parametrize("runs", [["nolabel"], ["x={missing}"]])
def test_lstm_heldout_refuses_bad_folders(tmp_path, runs):
    with pytest.raises(SystemExit) as e:
        _load("lstm_heldout").main(["--runs", *[r.format(missing=tmp_path) for r in runs]])
    assert e.value.code == 2


def test_planner_rules_writes_table_and_json(tmp_path):
    _load("planner_rules").main(["--out", str(tmp_path), "--seconds", "0.2", "--random", "1",
                                 "--paper-like", "1", "--settings", "off/1", "0.1/2"])
    d = json.loads((tmp_path / "planner-rules.json").read_text())
    assert list(d["summary"]) == ["off/1", "0.1/2"]
    assert d["summary"]["0.1/2"]["paper-like"]["runs"] == 1
    assert "| 0.1/2 | paper-like | 1 |" in (tmp_path / "planner-rules.md").read_text()


@pytest.mark.parametrize("args", [["--settings", "0.1"], ["--settings", "0/2"],
                                  ["--settings", "0.1/2", "0.1/2"], ["--seconds", "0.001"],
                                  ["--random", "0", "--paper-like", "0"], ["--seconds", "nan"]])
def test_planner_rules_refuses_bad_input(tmp_path, args):
    with pytest.raises(SystemExit) as e:
        _load("planner_rules").main(["--out", str(tmp_path), *args])
    assert e.value.code == 2
