"""The command line as a new user meets it, through the console script in a subprocess:
every reproducer of a lost-data or traceback report ends in one line on stderr and exit 2
(or the documented success), and leaves every input and unrelated folder byte-identical
(their sha256 is checked)."""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from jax4wis import datagen, lstm, rundir

_SCRIPT = os.path.join(os.path.dirname(sys.executable), "jax4wis")
CMD = [_SCRIPT] if os.path.isfile(_SCRIPT) else [sys.executable, "-m", "jax4wis.apps.cli"]


def run(*argv, cwd=None, timeout=300, env=None):
    p = subprocess.run([*CMD, *map(str, argv)], cwd=cwd, capture_output=True, text=True,
                       timeout=timeout, env=env)
    return p.returncode, p.stdout, p.stderr


def one_line(err):
    return len(err.strip().splitlines()) == 1 and "Traceback" not in err


def tree_hash(path) -> str:
    """sha256 over every file's relative path and bytes below ``path``."""
    h = hashlib.sha256()
    for d, dirs, files in sorted(os.walk(path)):
        dirs.sort()
        for f in sorted(files):
            full = os.path.join(d, f)
            h.update(os.path.relpath(full, path).encode())
            with open(full, "rb") as fh:
                h.update(fh.read())
    return h.hexdigest()


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A tiny open-loop data set at 100 Hz (the LSTM's rate)."""
    d = tmp_path_factory.mktemp("cli-safety") / "data"
    d.mkdir()
    datagen.generate(str(d), 3, 0.3, 100.0, seed=3, chunk=3, progress=False)
    return d


@pytest.fixture()
def run_folder(tmp_path):
    """A trained-LSTM folder (the shipped weights, copied)."""
    r = tmp_path / "run"
    shutil.copytree(lstm.DEFAULT_WEIGHTS, r)
    return r


def test_overwrite_never_deletes_an_input(data, tmp_path, run_folder):
    h = tree_hash(data)
    code, _, err = run("evaluate", "--data", data, "--out", data, "--overwrite",
                       "--estimators", "lstm", "--max-scenarios", "2")
    assert code == 2 and one_line(err) and "input" in err, err
    assert tree_hash(data) == h
    h = tree_hash(run_folder)
    code, _, err = run("simulate", "--estimator", "lstm", "--lstm", run_folder, "--out",
                       run_folder, "--overwrite", "--seconds", "0.5")
    assert code == 2 and one_line(err) and "--lstm" in err, err
    assert tree_hash(run_folder) == h


def test_overwrite_never_replaces_the_current_folder_or_a_foreign_one(tmp_path):
    x = tmp_path / "x"
    x.mkdir()
    (x / "notes.txt").write_text("mine")
    h = tree_hash(x)
    code, _, err = run("open-loop", "--manoeuvre", "step", "--seconds", "0.2", "--out", ".",
                       "--overwrite", cwd=x)
    assert code == 2 and one_line(err) and "current folder" in err, err
    code, _, err = run("open-loop", "--manoeuvre", "step", "--seconds", "0.2", "--out",
                       tmp_path, "--overwrite", cwd=x)  # a parent of the current folder
    assert code == 2 and one_line(err) and "current folder" in err, err
    code, _, err = run("open-loop", "--manoeuvre", "step", "--seconds", "0.2", "--out", x,
                       "--overwrite")
    assert code == 2 and one_line(err) and "not written by jax4wis" in err, err
    assert tree_hash(x) == h


@pytest.mark.parametrize("argv", [
    ["open-loop", "--manoeuvre", "step", "--seconds", "0.2"],
    ["simulate", "--seconds", "0.2"],
    ["generate", "--scenarios", "1", "--seconds", "0.2", "--rate-hz", "100"],
    ["tune-controller", "--steps", "1", "--trials", "1"],
])
def test_an_out_that_cannot_be_created_is_one_line(tmp_path, argv):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out in (afile / "sub", "/proc/jax4wis-cannot-write-here"):
        code, _, err = run(*argv, "--out", out)
        assert code == 2 and one_line(err), (out, err)
    assert afile.read_text() == "x"


def test_evaluate_and_tune_outs_that_cannot_be_created(data, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    code, _, err = run("evaluate", "--data", data, "--estimators", "ekf", "--out",
                       afile / "sub")
    assert code == 2 and one_line(err), err
    code, _, err = run("tune", "--data", data, "--trials", "1", "--out", afile / "sub")
    assert code == 2 and one_line(err), err


@pytest.mark.parametrize("argv, needle", [
    (["simulate", "--seconds", "1e9"], "duration must be in (0, 3600] s"),
    (["open-loop", "--manoeuvre", "step", "--seconds", "1e12"], "duration must be in"),
    (["generate", "--scenarios", "1", "--seconds", "1", "--seed", "99999999999999999999"],
     "seed must be in [0, 2^32)"),
    (["simulate", "--speed-kmh", "1e6"], "speed must be in (0, 250] km/h"),
    (["generate", "--scenarios", "100000000", "--seconds", "10"], "of disk"),
    (["simulate", "--scenarios", "100000000"], "of memory"),
    (["reproduce", "--epochs", "0"], "--epochs must be >= 1"),
    (["reproduce", "--full", "--epochs", "40"], "--epochs: not with --full"),
    (["reproduce", "--sequence-seconds", "11"], "sequence_seconds: from 0.01 s"),
    (["reproduce", "--sequence-seconds", "nan"], "sequence_seconds: from 0.01 s"),
])
def test_ranges_and_size_guards(tmp_path, argv, needle):
    out = tmp_path / "out"
    code, _, err = run(*argv, "--out", out)
    assert code == 2 and one_line(err) and needle in err, err
    assert not out.exists() and not [p for p in os.listdir(tmp_path) if p.startswith(".tmp")]


def _damaged_copy(data, tmp_path, how):
    bad = tmp_path / f"bad-{how}"
    shutil.copytree(data, bad)
    if how == "metadata":
        (bad / "metadata.json").write_text("{not json")
    else:  # a truncated shard
        f = bad / "shard_00000.sensors.npy"
        f.write_bytes(f.read_bytes()[:200])
    return bad


def test_damaged_data_sets_are_named_and_nothing_is_written(data, tmp_path):
    meta_bad = _damaged_copy(data, tmp_path, "metadata")
    code, _, err = run("evaluate", "--data", meta_bad, "--estimators", "ekf")
    assert code == 2 and one_line(err) and "metadata.json" in err and "--data" in err, err
    shard_bad = _damaged_copy(data, tmp_path, "shard")
    h = tree_hash(shard_bad)
    code, _, err = run("evaluate", "--data", shard_bad, "--estimators", "lstm")
    assert code == 2 and one_line(err) and "shard_00000.sensors.npy" in err, err
    assert "--data" in err and "--lstm" not in err, err
    t0 = time.perf_counter()
    code, _, err = run("tune", "--data", shard_bad, "--trials", "5", "--out",
                       tmp_path / "tune", "--no-progress")
    assert code == 2 and one_line(err) and "shard_00000.sensors.npy" in err, err
    assert time.perf_counter() - t0 < 60  # at once, not after a budget of failed trials
    assert not (tmp_path / "tune").exists()
    code, _, err = run("train", "--data", shard_bad, "--out", tmp_path / "train",
                       "--no-progress")
    assert code == 2 and one_line(err) and "shard_00000.sensors.npy" in err, err
    assert "allow_pickle" not in err and err.count("jax4wis train") == 1, err
    assert not (tmp_path / "train").exists()
    assert tree_hash(shard_bad) == h


def test_train_refuses_an_unrelated_folder_and_names_its_flags(data, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.tex").write_text("x")
    h = tree_hash(other)
    code, _, err = run("train", "--data", data, "--out", other, "--no-progress")
    assert code == 2 and one_line(err) and "did not write" in err, err
    assert tree_hash(other) == h
    code, _, err = run("train", "--data", data, "--out", tmp_path / "r", "--epochs", "zero")
    assert code == 2 and one_line(err) and err.count("jax4wis train") == 1, err


def test_stale_temp_folders_are_removed_and_outputs_follow_the_umask(tmp_path):
    stale = tmp_path / ".tmp-out-pid999999999-abcd"   # a pid no process has
    stale.mkdir()
    (stale / "half.npz").write_bytes(b"0" * 1000)
    other = tmp_path / ".tmp-out-2-pid999999999-abcd"  # another output's (out-2): kept
    other.mkdir()
    out = tmp_path / "out"
    p = subprocess.run(["sh", "-c", 'umask 022 && exec "$@"', "sh", *CMD, "open-loop",
                        "--manoeuvre", "step", "--seconds", "0.2", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert not stale.exists() and other.exists()
    assert os.stat(out).st_mode & 0o777 == 0o755
    assert os.path.isfile(out / rundir.MARKER)


def _wait_for(pred, timeout=240, proc=None):
    t0 = time.time()
    while not pred():
        if time.time() - t0 > timeout or (proc is not None and proc.poll() is not None):
            raise TimeoutError("the condition never held while the process ran")
        time.sleep(0.02)


def test_sigterm_is_handled_like_ctrl_c(tmp_path):
    out = tmp_path / "out"
    p = subprocess.Popen([*CMD, "open-loop", "--manoeuvre", "step", "--seconds", "0.2",
                          "--out", str(out)], stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: any(n.startswith(".tmp-out") for n in os.listdir(tmp_path)))
    p.send_signal(signal.SIGTERM)
    err = p.communicate(timeout=240)[1]
    assert p.returncode == 130 and "interrupted" in err, err
    assert not out.exists() and not os.listdir(tmp_path)


def test_a_killed_generate_resumes_shard_by_shard(tmp_path):
    argv = ["generate", "--scenarios", "40", "--seconds", "0.5", "--rate-hz", "100",
            "--chunk", "2", "--seed", "5", "--no-progress"]
    ref = tmp_path / "ref"
    assert run(*argv, "--out", ref)[0] == 0
    out = tmp_path / "out"
    p = subprocess.Popen([*CMD, *argv, "--out", str(out)], stderr=subprocess.DEVNULL)

    def one_shard_done():
        tmps = [n for n in os.listdir(tmp_path) if n.startswith(".tmp-out")]
        return tmps and os.path.isfile(tmp_path / tmps[0] / datagen.ShardProgress.FILE)
    _wait_for(one_shard_done, proc=p)
    p.send_signal(signal.SIGKILL)
    p.wait()
    tmp = [n for n in os.listdir(tmp_path) if n.startswith(".tmp-out")][0]
    done = json.loads((tmp_path / tmp / datagen.ShardProgress.FILE).read_text())
    assert 1 <= done["chunks_done"] < 20 and not out.exists()
    code, _, err = run(*argv, "--out", out)
    assert code == 0, err
    # the same bytes as a run never interrupted, and nothing left behind
    assert tree_hash(out) == tree_hash(ref)
    assert sorted(os.listdir(tmp_path)) == ["out", "ref"]
    a = np.load(out / "shard_00000.forces.npy")
    assert a.shape[0] == 2


TINY_TRAIN = ["--epochs", "1", "--batch", "2", "--sequence-length", "10", "--hidden", "4",
              "--layers", "1", "--validation-frequency", "2", "--no-progress"]


def test_a_resume_with_other_settings_names_the_flag(data, tmp_path):
    out = tmp_path / "run"
    code, _, err = run("train", "--data", data, "--out", out, *TINY_TRAIN)
    assert code == 0, err
    h = tree_hash(out)
    code, _, err = run("train", "--data", data, "--out", out, *TINY_TRAIN[2:], "--epochs", "2")
    assert code == 2 and one_line(err) and "--restart" in err and "resume=False" not in err, err
    assert tree_hash(out) == h


def test_a_torn_tuning_log_is_reported_once_and_failed_trials_exit_1(data, tmp_path):
    # the tiny data set is shorter than the quick space's sequences: the trial fails, is
    # logged, and the command says so (exit 1, not 0 with a best_config that is not there)
    out = tmp_path / "tune"
    code, _, err = run("tune", "--data", data, "--trials", "1", "--out", out, "--no-progress")
    assert code == 1 and one_line(err) and "all 1 trials failed" in err, err
    assert not (out / "best_config.json").exists()
    with open(out / "trials.jsonl", "a") as f:
        f.write('{"kind": "trial", "ind')   # a crash mid-write
    code, _, err = run("tune", "--data", data, "--trials", "1", "--out", out, "--no-progress")
    lines = err.strip().splitlines()
    assert code == 1 and sum("ignoring a torn last line" in ln for ln in lines) == 1, err
    assert len(lines) == 2 and "Traceback" not in err, err
