"""The README's and docs/reproduce.md's result numbers equal the committed results file
(docs/reproduce-results.json, written by ``jax4wis reproduce --pretrained``; the tables are
written from it by ``python -m jax4wis.apps.tables``): a table
that was not rerun, or was edited by hand, fails here."""

import json
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
RES = json.loads((ROOT / "docs" / "reproduce-results.json").read_text())
WHEELS = ("FL", "FR", "RL", "RR")
_INFO = RES.get("lstm") or {}
_N = len(_INFO.get("seeds") or [None])
ROWS = {"oracle forces": "4wisd-dyc/oracle",
        (f"LSTM ({_INFO['source']})" if _N == 1 else f"LSTM (median of {_N} {_INFO['source']})"):
        "4wisd-dyc/lstm", "EKF (ours)": "4wisd-dyc/ekf"}


def _table_rows(text):
    """{first cell: [cells]} of the markdown table rows in ``text``."""
    out = {}
    for line in text.splitlines():
        if line.startswith("| ") and not line.startswith("| ---"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            out.setdefault(cells[0], cells)
    return out


def _pct(x):
    return f"{round(100 * x)} %"


@pytest.mark.parametrize("page", ["README.md", "docs/reproduce.md"])
def test_paper_scene_table_is_the_results_file(page):
    rows = _table_rows((ROOT / page).read_text())
    for label, key in ROWS.items():
        m = RES["paper_scene"][key]
        cells = rows[label]
        assert cells[1] == f"{m['max_departure_m']:.2f}", (page, label, cells)
        assert cells[2] == ("yes" if m["left_road"] else "no"), (page, label, cells)
        fy = cells[-1]
        want = ("0" if key.endswith("oracle")
                else " / ".join(f"{m['rmse_fy_N'][w]:.0f}" for w in WHEELS))
        assert fy == want, (page, label, fy, want)


def test_readme_sweep_sentence_is_the_results_file():
    text = " ".join((ROOT / "README.md").read_text().split())
    f = {k: v["summary"]["feasible"] for k, v in RES["sweep"].items()}
    n = f["4wisd-dyc/oracle"]["runs"]
    ok = {k: v["on_road_no_collision_rate"] for k, v in f.items()}
    assert f"among the {n} a point mass could pass" in text
    assert f"obstacle in {_pct(ok['4wisd-dyc/oracle'])} of the runs with oracle forces" in text
    assert f"4wis {_pct(ok['4wis/oracle'])}, fws {_pct(ok['fws/oracle'])}" in text
    hits = round(f["4wisd-dyc/oracle"]["collision_rate"] * n)
    assert f"{hits} of {n} hit the obstacle" in text
    sd = RES.get("lstm_seeds")
    r = sd["over_seeds"]["sweep_feasible"]["on_road_no_collision_rate"] if sd else None
    if sd:
        rng = {_pct(r["min"]), _pct(r["max"])}
        rng = rng.pop() if len(rng) == 1 else f"{_pct(r['min'])}-{_pct(r['max'])}"
    assert (f"{_pct(r['median'])} with the LSTM (median of {r['n']} trained, {rng})" if sd
            else f"{_pct(ok['4wisd-dyc/lstm'])} with the shipped LSTM") in text
    assert f"{_pct(ok['4wisd-dyc/ekf'])} with the EKF" in text
    med = f["4wisd-dyc/oracle"]["median_max_departure_m"]
    assert f"median maximum departure {med:.2f} m (oracle)" in text


def test_reproduce_md_sweep_table_is_the_results_file():
    rows = _table_rows((ROOT / "docs" / "reproduce.md").read_text())
    names = {"4wisd-dyc / oracle": "4wisd-dyc/oracle", "4wis / oracle": "4wis/oracle",
             "fws / oracle": "fws/oracle", "4wisd-dyc / LSTM (case 1)": "4wisd-dyc/lstm",
             "4wisd-dyc / EKF (case 1)": "4wisd-dyc/ekf", "4wisd-dyc / none": "4wisd-dyc/none"}
    for label, key in names.items():
        s = RES["sweep"][key]["summary"]
        f = s["feasible"]
        cells = rows[label]
        for cell, k in zip(cells[1:4], ("on_road_no_collision_rate", "collision_rate",
                                        "left_road_rate")):
            assert re.fullmatch(rf"{f[k]:.3f} \({s[k]:.3f}\)", cell), (label, k, cell)
        assert cells[4] == f"{f['median_max_departure_m']:.2f}", (label, cells)


def test_generated_blocks_are_up_to_date():
    """Every generated block equals what ``jax4wis.apps.tables`` writes from the committed
    results file (``python -m jax4wis.apps.tables`` rewrites them)."""
    from jax4wis.apps import tables

    for page in tables.PAGES:
        text = (ROOT / page).read_text()
        assert tables.blocks_in(text) == tables.PAGE_BLOCKS[page], page
        assert tables.render(text, RES) == text, f"{page} is stale: python -m jax4wis.apps.tables"
    with pytest.raises(ValueError, match="unknown generated block"):
        tables.render("<!-- generated: nope -->\n<!-- /generated -->", RES)


def test_from_run_copies_results_report_and_figures(tmp_path):
    from jax4wis.apps import tables

    run, root = tmp_path / "run", tmp_path / "root"
    (root / "docs" / "figures" / "reproduce").mkdir(parents=True)
    (root / "docs" / "figures" / "reproduce" / "old.png").write_bytes(b"old")
    run.mkdir()
    (run / "results.json").write_text('{"a": 1}')
    (run / "report.md").write_text("x ![paths](fig12_paths.png) y [not](a.md)\n")
    (run / "fig12_paths.png").write_bytes(b"png")
    tables.take_run(str(run), str(root))
    assert (root / "docs" / "reproduce-results.json").read_text() == '{"a": 1}'
    assert (root / "docs" / "reproduce-report.md").read_text() == \
        "x ![paths](figures/reproduce/fig12_paths.png) y [not](a.md)\n"
    assert sorted(p.name for p in (root / "docs" / "figures" / "reproduce").iterdir()) == \
        ["fig12_paths.png"]
    with pytest.raises(SystemExit, match="no results.json"):
        tables.take_run(str(tmp_path), str(root))


def test_compare_gives_each_runs_medians_over_its_seeds():
    """``tables --compare``: one row per run, the over-seeds medians and ranges of the
    results file, the worst wheel's median RMSE, the Table III count per network."""
    from jax4wis.apps import tables

    row = _table_rows("\n".join(tables.compare_lstms([("docs", RES)])))["docs"]
    ps = RES["lstm_seeds"]["over_seeds"]["paper_scene"]
    d = ps["max_departure_m"]
    assert row[1] == _INFO.get("inputs", "imu")
    assert row[3] == f"{d['median']:.2f} [{d['min']:.2f}-{d['max']:.2f}]"
    assert row[5] == f"{max(v['median'] for v in ps['rmse_fy_N'].values()):.0f}"
    n = len(RES["lstm_seeds"]["per_seed"])
    assert re.fullmatch(rf"\d of {n}", row[9])
    with pytest.raises(ValueError, match="no LSTM seeds"):
        tables.compare_lstms([("x", {**RES, "lstm_seeds": None})])
