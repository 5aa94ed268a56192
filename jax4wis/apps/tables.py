"""The README's and docs/reproduce.md's result tables, written from a reproduce results file.

Each generated block sits between ``<!-- generated: NAME -->`` and ``<!-- /generated -->``
in a page; ``write`` replaces every block's body with what ``BLOCKS[NAME]`` makes of the
results, so the pages never drift from the committed results file:

    python -m jax4wis.apps.tables                      # rewrite README.md, docs/reproduce.md
    python -m jax4wis.apps.tables --check              # exit 1 if a page is stale
    python -m jax4wis.apps.tables --from-run runs/reproduce   # take a run's results first

``--from-run DIR`` copies a reproduce run's results.json to docs/reproduce-results.json,
its figures to docs/figures/reproduce/ and its report.md (figure links rewritten) to
docs/reproduce-report.md, then rewrites the blocks.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import textwrap

WHEELS = ("FL", "FR", "RL", "RR")
PAGES = ("README.md", os.path.join("docs", "reproduce.md"))
RESULTS = os.path.join("docs", "reproduce-results.json")

_BLOCK = re.compile(r"(<!-- generated: ([\w-]+) -->\n)(.*?)(<!-- /generated -->)", re.S)


def _yes(v):
    return "yes" if v else "no"


def _fy(m, key):
    if key.endswith("oracle"):
        return "0"
    return " / ".join(f"{m['rmse_fy_N'][w]:.0f}" for w in WHEELS)


def _pct(x):
    return f"{round(100 * x)} %"


#: (label, results key) of the paper-scene rows
PAPER_ROWS = (("oracle forces", "4wisd-dyc/oracle"), ("LSTM", "4wisd-dyc/lstm"),
              ("EKF (ours)", "4wisd-dyc/ekf"), ("EKF, Magic Formula tire", "4wisd-dyc/ekf-mf"))
PAPER_NUMBERS = (("LSTM (paper)", "0.32", "295 / 288 / 251 / 138"),
                 ("EKF (paper)", "1.28", "998 / 718 / 729 / 519"))


def lstm_label(res) -> str:
    """'LSTM (shipped)', or 'LSTM (median of 3 trained)' and the like."""
    info = res.get("lstm") or {}
    n = len(info.get("seeds") or [None])
    return f"LSTM ({info.get('source', '?')})" if n == 1 else f"LSTM (median of {n} {info['source']})"


def _rows(res, rows=PAPER_ROWS):
    return [(lstm_label(res) if label == "LSTM" else label, key) for label, key in rows]


def paper_scene_short(res) -> str:
    """README: 4wisd-dyc on the paper scene per estimator, and the paper's rows."""
    ps = res["paper_scene"]
    lines = ["| estimator | max departure [m] | left road | Fy RMSE FL/FR/RL/RR [N] |",
             "| --- | ---: | --- | --- |"]
    for label, key in _rows(res):
        if key in ps and ps[key] is not None:
            m = ps[key]
            lines.append(f"| {label} | {m['max_departure_m']:.2f} | {_yes(m['left_road'])} | "
                         f"{_fy(m, key)} |")
    lines += [f"| {label} | {dep} | no | {fy} |" for label, dep, fy in PAPER_NUMBERS]
    return "\n".join(lines) + "\n"


def paper_scene_long(res) -> str:
    """docs/reproduce.md: the same with collisions, side-slip errors and ``none``."""
    ps = res["paper_scene"]
    lines = ["| 4wisd-dyc, paper scene | max departure [m] | left road | collision | "
             "max side-slip error [deg] | Fy RMSE FL/FR/RL/RR [N] |",
             "| --- | ---: | --- | --- | ---: | --- |"]
    for label, key in _rows(res, PAPER_ROWS + (("none (linear-tire guess)", "4wisd-dyc/none"),)):
        m = ps.get(key)
        if m is None:
            continue
        fy = _fy(m, key)    # over the steps before a stop, if the run left the road
        lines.append(f"| {label} | {m['max_departure_m']:.2f} | {_yes(m['left_road'])} | "
                     f"{_yes(m['collision'])} | {m.get('max_beta_error_deg', 0.0):.2f} | {fy} |")
    lines += [f"| {label} | {dep} | no | no | | {fy} |" for label, dep, fy in PAPER_NUMBERS]
    return "\n".join(lines) + "\n"


#: (label, results key) of the sweep rows
SWEEP_ROWS = (("4wisd-dyc / oracle", "4wisd-dyc/oracle"), ("4wis / oracle", "4wis/oracle"),
              ("fws / oracle", "fws/oracle"), ("4wisd-dyc / LSTM (case 1)", "4wisd-dyc/lstm"),
              ("4wisd-dyc / EKF (case 1)", "4wisd-dyc/ekf"),
              ("4wisd-dyc / EKF, Magic Formula tire (case 1)", "4wisd-dyc/ekf-mf"),
              ("4wisd-dyc / none", "4wisd-dyc/none"))


def sweep_table(res) -> str:
    """docs/reproduce.md: sweep rates over the feasible scenes (all in brackets)."""
    sw = res["sweep"]
    any_key = next(iter(sw))
    n_f = sw[any_key]["summary"]["feasible"]["runs"]
    n = sw[any_key]["summary"]["runs"]
    lines = [f"The sweep (rates over the {n_f} feasible scenes of {n}; all {n} in brackets):",
             "", "| controller / estimator | on road, no collision | collision | left road | "
             "median max departure [m] |", "| --- | ---: | ---: | ---: | ---: |"]
    for label, key in SWEEP_ROWS:
        if key not in sw:
            continue
        s = sw[key]["summary"]
        f = s["feasible"]
        cells = [f"{f[k]:.3f} ({s[k]:.3f})" for k in ("on_road_no_collision_rate",
                                                       "collision_rate", "left_road_rate")]
        lines.append(f"| {label} | " + " | ".join(cells)
                     + f" | {f['median_max_departure_m']:.2f} |")
    return "\n".join(lines) + "\n"


def sweep_sentence(res) -> str:
    """README: the sweep in one paragraph."""
    f = {k: v["summary"]["feasible"] for k, v in res["sweep"].items()}
    n_all = res["sweep"]["4wisd-dyc/oracle"]["summary"]["runs"]
    n = f["4wisd-dyc/oracle"]["runs"]
    ok = {k: v["on_road_no_collision_rate"] for k, v in f.items()}
    hits = round(f["4wisd-dyc/oracle"]["collision_rate"] * n)   # a rate over all runs
    sd = res.get("lstm_seeds")
    if sd:
        r = sd["over_seeds"]["sweep_feasible"]["on_road_no_collision_rate"]
        rng = (_pct(r["min"]) if _pct(r["min"]) == _pct(r["max"])
               else f"{_pct(r['min'])}-{_pct(r['max'])}")
        ests = f"{_pct(r['median'])} with the LSTM (median of {r['n']} trained, {rng}), "
    else:
        ests = f"{_pct(ok['4wisd-dyc/lstm'])} with the {lstm_label(res)[6:-1]} LSTM, "
    if "4wisd-dyc/ekf-mf" in ok:
        ests += (f"{_pct(ok['4wisd-dyc/ekf'])} with the EKF and "
                 f"{_pct(ok['4wisd-dyc/ekf-mf'])} with its Magic-Formula peer")
    else:
        ests += f"{_pct(ok['4wisd-dyc/ekf'])} with the EKF"
    text = (f"Over the sweep ({n_all} random scenes: 40-120 km/h, obstacle 30-100 m, a low-mu "
            f"patch 0.1-0.85 before, over or after it, a quarter split-mu), among the {n} a "
            f"point mass could pass (`jax4wis/feasibility.py`), the car stays on the road "
            f"and misses the obstacle in {_pct(ok['4wisd-dyc/oracle'])} of the runs with "
            f"oracle forces (4wisd-dyc; 4wis {_pct(ok['4wis/oracle'])}, fws "
            f"{_pct(ok['fws/oracle'])}; {hits} of {n} hit the obstacle), {ests} (case-1 "
            f"noise); median maximum departure "
            f"{f['4wisd-dyc/oracle']['median_max_departure_m']:.2f} m (oracle).")
    return textwrap.fill(text, width=90, break_on_hyphens=False) + "\n"


def _fill(text):
    return textwrap.fill(text, width=90, break_on_hyphens=False) + "\n"


def _dep(ps, key):
    m = ps.get(key)
    return "n/a" if m is None else f"{m['max_departure_m']:.2f} m"


def paper_scene_sentence(res) -> str:
    """README: oracle forces on the paper scene per controller, against the 0.2 m target."""
    ps = res["paper_scene"]
    d = ps["4wisd-dyc/oracle"]["max_departure_m"]
    return _fill(f"On the paper scene oracle forces depart {d:.2f} m with 4wisd-dyc (target "
                 f"at most 0.2 m: {'met' if d <= 0.2 else 'not met'}; 4wis "
                 f"{_dep(ps, '4wis/oracle')}, fws {_dep(ps, 'fws/oracle')}).")


def peer_bullet(res) -> str:
    """README: the EKF's Magic-Formula peer on the paper scene."""
    m = res["paper_scene"].get("4wisd-dyc/ekf-mf")
    if m is None:
        return "- (the EKF's Magic-Formula peer was not run)\n"
    fy = [m["rmse_fy_N"][w] for w in WHEELS]
    return ("- " + _fill(
        f"The EKF with the plant's Magic Formula tire (`--estimator ekf-mf`), given the true "
        f"road friction as reproduce gives every DYC, drives the paper scene at "
        f"{m['max_departure_m']:.2f} m with Fy RMSE {min(fy):.0f}-{max(fy):.0f} N; with the "
        f"friction it estimates itself it does worse ([docs/estimators.md]"
        f"(docs/estimators.md)).").rstrip("\n").replace("\n", "\n  ") + "\n")


def paper_scene_notes(res) -> str:
    """docs/reproduce.md: other controllers, toe, and the noise cases in one paragraph."""
    ps, nc = res["paper_scene"], res["noise_cases"]
    toe = max(m["final_toe_deg"] for m in ps.values() if m is not None)
    parts = []
    for est, name in (("ekf", "the EKF"), ("ekf-mf", "its Magic-Formula peer"),
                      ("lstm", "the LSTM")):
        if est in nc:
            ms = [nc[est][c]["metrics"] for c in ("case1", "case2")]
            out = ("" if all(m and not (m["collision"] or m["left_road"]) for m in ms)
                   else " (a run left the road or hit the obstacle: see the report)")
            parts.append(f"{name} {' / '.join(_fmt_dep(m) for m in ms)} m{out}")
    rel = {e: sum(nc[e]["case2"]["relative_error_fy"].values()) / 4 for e in nc
           if "relative_error_fy" in nc[e]["case2"]}
    text = (f"Oracle forces with the other controllers: 4wis {_dep(ps, '4wis/oracle')}, fws "
            f"{_dep(ps, 'fws/oracle')}. At the end of every paper-scene run the toe (left "
            f"minus right steer, each axle) is at most {toe:.2g} deg. Noise (4wisd-dyc, cases "
            f"1 / 2): " + ", ".join(parts) + ". Case-2 mean Fy relative error (eq. 58): "
            + ", ".join(f"{v:.2f} ({k})" for k, v in rel.items()) + ".")
    return _fill(text)


def _fmt_dep(m):
    return "n/a" if m is None else f"{m['max_departure_m']:.2f}"


def targets(res) -> str:
    """docs/reproduce.md: the closed-loop targets (oracle forces, 4wisd-dyc), met or not."""
    m = res["paper_scene"]["4wisd-dyc/oracle"]
    f = res["sweep"]["4wisd-dyc/oracle"]["summary"]["feasible"]
    n = f["runs"]
    toe = max(mm["final_toe_deg"] for mm in res["paper_scene"].values() if mm is not None)
    hits = round(f["collision_rate"] * n)   # a rate over all runs (metrics.summarize)
    rows = [("paper scene: max departure", "at most 0.2 m", f"{m['max_departure_m']:.2f} m",
             m["max_departure_m"] <= 0.2),
            ("paper scene: collision", "none", _yes(m["collision"]), not m["collision"]),
            ("paper scene: toe at the end, every run", "under 0.5 deg", f"{toe:.2g} deg",
             toe < 0.5),
            ("sweep, feasible: on the road", "at least 95 %",
             f"{100 * (1 - f['left_road_rate']):.1f} %", 1 - f["left_road_rate"] >= 0.95),
            ("sweep, feasible: collisions", "none", f"{hits} of {n}", hits == 0),
            ("sweep, feasible: median max departure", "at most 0.3 m",
             f"{f['median_max_departure_m']:.2f} m", f["median_max_departure_m"] <= 0.3)]
    lines = ["| target (4wisd-dyc, oracle forces) | wanted | measured | |",
             "| --- | --- | ---: | --- |"]
    lines += [f"| {a} | {b} | {c} | {'met' if ok else 'not met'} |" for a, b, c, ok in rows]
    return "\n".join(lines) + "\n"


def estimator_targets(res) -> str:
    """docs/reproduce.md: the estimator targets (the LSTM's medians over its seeds)."""
    ps, nc = res["paper_scene"], res["noise_cases"]
    sd = (res.get("lstm_seeds") or {}).get("over_seeds")
    ml = ps["4wisd-dyc/lstm"]
    med = (lambda f, w: sd["paper_scene"][f][w]["median"]) if sd else (
        lambda f, w: ml[f][w])
    fy = max(med("rmse_fy_N", w) for w in WHEELS)
    fx = max(med("rmse_fx_N", w) for w in WHEELS)
    dep = sd["paper_scene"]["max_departure_m"]["median"] if sd else ml["max_departure_m"]
    fail = sd["paper_scene"]["failed_runs"] if sd else int(ml["collision"] or ml["left_road"])
    n = len(res["lstm_seeds"]["per_seed"]) if sd else 1
    bad_noise = {e: sum(bool(nc[e][c]["metrics"] is None or nc[e][c]["metrics"]["collision"]
                             or nc[e][c]["metrics"]["left_road"]) for c in ("case1", "case2"))
                 for e in ("lstm", "ekf") if e in nc}
    c1 = (sd["noise_cases"]["case1"]["max_departure_m"]["median"] if sd
          else nc["lstm"]["case1"]["metrics"]["max_departure_m"])
    lr_l = (sd["sweep_feasible"]["left_road_rate"]["median"] if sd else
            res["sweep"]["4wisd-dyc/lstm"]["summary"]["feasible"]["left_road_rate"])
    lr_o = res["sweep"]["4wisd-dyc/oracle"]["summary"]["feasible"]["left_road_rate"]
    beta = (sd["paper_scene"]["max_beta_error_deg"]["median"] if sd
            else ml["max_beta_error_deg"])
    who = f"median of {n}" if sd else "one network"
    rows = [(f"paper scene: Fy RMSE, worst wheel ({who})", "at most 300 N", f"{fy:.0f} N",
             fy <= 300),
            (f"paper scene: Fx RMSE, worst wheel ({who})", "at most 250 N", f"{fx:.0f} N",
             fx <= 250),
            (f"paper scene: max departure ({who})", "at most 0.35 m", f"{dep:.2f} m",
             dep <= 0.35),
            ("paper scene: LSTM runs that left the road or hit the obstacle", "none",
             f"{fail} of {n}", fail == 0),
            ("noise cases 1, 2: runs that failed (median LSTM network; EKF)", "none",
             ", ".join(f"{k}: {v} of 2" for k, v in bad_noise.items()),
             not any(bad_noise.values())),
            (f"noise case 1: LSTM max departure ({who})", "at most 0.6 m", f"{c1:.2f} m",
             c1 <= 0.6),
            ("sweep, feasible, case 1: left road, LSTM against oracle", "at most 5 points above",
             f"{100 * lr_l:.1f} % against {100 * lr_o:.1f} %", lr_l - lr_o <= 0.05),
            (f"paper scene: LSTM max side-slip error ({who})", "under 1 deg",
             f"{beta:.2f} deg", beta < 1.0)]
    lines = ["| target (4wisd-dyc, estimated forces) | wanted | measured | |",
             "| --- | --- | ---: | --- |"]
    lines += [f"| {a} | {b} | {c} | {'met' if ok else 'not met'} |" for a, b, c, ok in rows]
    return "\n".join(lines) + "\n"


def sweep_failures(res) -> str:
    """docs/reproduce.md: every feasible sweep scene 4wisd-dyc with oracle forces failed."""
    from jax4wis.apps.report import outcome

    lines = []
    for r in res["sweep"]["4wisd-dyc/oracle"]["runs"]:
        m, sp, lb = r["metrics"], r["scenario"], r["feasibility"]
        if not lb["feasible"] or (m and not (m["collision"] or m["left_road"])):
            continue
        what = outcome(m)
        side = ("" if sp.get("patch_y1_m", 1e6) > 1e5 and sp.get("patch_y0_m", -1e6) < -1e5
                else ", split-mu")
        lines.append(f"- {what}: {sp['speed_kmh']:.0f} km/h, obstacle at "
                     f"{sp['obstacle_x_m']:.0f} m ({lb['time_s']:.1f} s ahead), patch mu "
                     f"{sp['mu_low']:.2f} from {sp['patch_x0_m']:.0f} to {sp['patch_x1_m']:.0f} "
                     f"m{side}; the point mass needs {lb['a_required_mps2']:.1f} of "
                     f"{lb['a_max_mps2']:.1f} m/s^2")
    return "\n".join(lines or ["- none"]) + "\n"


def claims_sentence(res) -> str:
    """README: the paper's three claims, judged on each trained LSTM (``report``)."""
    from jax4wis.apps import report as rp

    sd, me = res.get("lstm_seeds"), res["paper_scene"].get("4wisd-dyc/ekf")
    if me is None or "4wisd-dyc/lstm" not in res["paper_scene"]:
        return "(the EKF and LSTM runs were not made)\n"
    per = ([(p["paper_scene"], p["noise_cases"]) for p in sd["per_seed"]] if sd else
           [(res["paper_scene"]["4wisd-dyc/lstm"], res["noise_cases"].get("lstm", {}))])
    ne = res["noise_cases"].get("ekf", {}).get("case2", {}).get("relative_error_fy")
    e2 = res["noise_cases"].get("ekf", {}).get("case2", {})
    # counted as holding only where the runs compared stayed on the road (report.py)
    t3 = sum(rp.table_iii_holds(m, me) is True for m, _ in per)
    tr = sum(rp.tracking_verdict(m, me) == "holds" for m, _ in per)
    nz = sum(bool(ne) and "relative_error_fy" in nc.get("case2", {})
             and rp.clean(nc["case2"].get("metrics")) and rp.clean(e2.get("metrics"))
             and rp._mean(nc["case2"]["relative_error_fy"]) > rp._mean(ne) for _, nc in per)
    n = len(per)
    v = lambda k: "holds" if 2 * k > n else "does not hold"  # noqa: E731
    return _fill(f"The paper's claims, judged on each of {n} LSTM{'s' if n > 1 else ''} "
                 f"([report](docs/reproduce-report.md)): the loop tracks better with the LSTM than with the EKF: "
                 f"{v(tr)} ({tr} of {n}); the LSTM's force RMSE is below the EKF's in most "
                 f"channels (Table III): {v(t3)} ({t3} of {n}); the LSTM is the more "
                 f"noise-sensitive (Fig. 16): {v(nz)} ({nz} of {n}).")


def lstm_seeds(res) -> str:
    """docs/reproduce.md: the LSTM's numbers over its training seeds (report.md's table)."""
    from jax4wis.apps.report import seeds_table

    lines = seeds_table(res)
    if not lines:
        src = (res.get("lstm") or {}).get("source", "?")
        return f"One LSTM ({src}): no spread over training seeds.\n"
    return "\n".join(lines[2:]).strip() + "\n"


def sideslip(res) -> str:
    """docs/reproduce.md: observer against the paper's eq. 21-22 side-slip (report.md's
    table)."""
    from jax4wis.apps.report import sideslip_table

    lines = sideslip_table(res)
    if not lines:
        return "No LSTM stage in this run: no side-slip comparison.\n"
    return "\n".join(lines[4:]).strip() + "\n"


BLOCKS = {"paper-scene-short": paper_scene_short, "paper-scene-long": paper_scene_long,
          "sweep-table": sweep_table, "sweep-sentence": sweep_sentence,
          "paper-scene-sentence": paper_scene_sentence, "peer-bullet": peer_bullet,
          "paper-scene-notes": paper_scene_notes, "targets": targets,
          "sweep-failures": sweep_failures, "lstm-seeds": lstm_seeds,
          "claims-sentence": claims_sentence, "estimator-targets": estimator_targets,
          "sideslip": sideslip}
#: the blocks each page must carry (a page that lost one fails the staleness test)
PAGE_BLOCKS = {"README.md": {"paper-scene-short", "sweep-sentence", "paper-scene-sentence",
                             "peer-bullet", "claims-sentence"},
               os.path.join("docs", "reproduce.md"): {"paper-scene-long", "sweep-table",
                                                      "paper-scene-notes", "targets",
                                                      "sweep-failures", "lstm-seeds",
                                                      "estimator-targets", "sideslip"}}


def blocks_in(text) -> set:
    """The names of the generated blocks in a page."""
    return {m.group(2) for m in _BLOCK.finditer(text)}


def render(text: str, res) -> str:
    """``text`` with every generated block's body rewritten from ``res``."""
    def sub(m):
        name = m.group(2)
        if name not in BLOCKS:
            raise ValueError(f"unknown generated block {name!r}; known: {', '.join(BLOCKS)}")
        return m.group(1) + BLOCKS[name](res) + m.group(4)
    return _BLOCK.sub(sub, text)


FIGURES = os.path.join("docs", "figures", "reproduce")


def take_run(run_dir, root="."):
    """A reproduce run's results.json, report.md and figures into docs (module docstring)."""
    import glob
    import shutil

    for name in ("results.json", "report.md"):
        if not os.path.isfile(os.path.join(run_dir, name)):
            raise SystemExit(f"{run_dir}: no {name}; is it a reproduce output folder?")
    shutil.copyfile(os.path.join(run_dir, "results.json"), os.path.join(root, RESULTS))
    figs = os.path.join(root, FIGURES)
    shutil.rmtree(figs, ignore_errors=True)
    os.makedirs(figs)
    for png in sorted(glob.glob(os.path.join(run_dir, "*.png"))):
        shutil.copyfile(png, os.path.join(figs, os.path.basename(png)))
    with open(os.path.join(run_dir, "report.md")) as f:
        text = re.sub(r"\]\(([\w.-]+\.png)\)", r"](figures/reproduce/\1)", f.read())
    with open(os.path.join(root, "docs", "reproduce-report.md"), "w") as f:
        f.write(text)


def _mr(st, fmt):
    """"median [min-max]" of an ``over_seeds`` entry."""
    return f"{st['median']:{fmt}} [{st['min']:{fmt}}-{st['max']:{fmt}}]"


def compare_lstms(named) -> list[str]:
    """A markdown table setting the LSTMs of several reproduce results side by side
    (``named``: [(label, results dict)]), medians and ranges over their seeds: what the
    README's and reproduce.md's blocks give for one run."""
    head = ("| run | LSTM inputs | training data | paper scene: max departure [m] | "
            "max side-slip error [deg] | Fy RMSE, worst wheel [N] | Fx RMSE, worst wheel "
            "[N] | case 1: max departure [m] | sweep, feasible, case 1: left road | "
            "Table III claim holds |")
    from jax4wis.apps import report as rp

    lines = [head, "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
    for label, res in named:
        info, sd = res.get("lstm") or {}, res.get("lstm_seeds") or {}
        over = sd.get("over_seeds")
        if not over:
            raise ValueError(f"{label}: no LSTM seeds in these results (--pretrained?)")
        ps, nc, sw = over["paper_scene"], over["noise_cases"], over.get("sweep_feasible")
        worst = lambda k: max(v["median"] for v in ps[k].values())  # noqa: E731
        me, per = res["paper_scene"].get("4wisd-dyc/ekf"), sd["per_seed"]
        t3 = (f"{sum(rp.table_iii_holds(p['paper_scene'], me) is True for p in per)} of "
              f"{len(per)}" if me else "")
        left = f"{100 * sw['left_road_rate']['median']:.1f} %" if sw else ""
        lines.append(f"| {label} | {info.get('inputs', 'imu')} | "
                     f"{info.get('training_data', 'random')} | "
                     f"{_mr(ps['max_departure_m'], '.2f')} | "
                     f"{_mr(ps['max_beta_error_deg'], '.2f')} | {worst('rmse_fy_N'):.0f} | "
                     f"{worst('rmse_fx_N'):.0f} | {_mr(nc['case1']['max_departure_m'], '.2f')} | "
                     f"{left} | {t3} |")
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--results", default=RESULTS, help=f"results file (default {RESULTS})")
    ap.add_argument("--root", default=".", help="project root holding the pages")
    ap.add_argument("--check", action="store_true", help="only check; exit 1 if stale")
    ap.add_argument("--from-run", metavar="DIR", default=None,
                    help="a reproduce output folder: its results, report and figures go to "
                    "docs first")
    ap.add_argument("--compare", nargs="+", metavar="LABEL=DIR", default=None,
                    help="print a table of the LSTMs of these reproduce output folders "
                    "(medians and ranges over seeds) and exit")
    a = ap.parse_args(argv)
    if a.compare:
        named = []
        for item in a.compare:
            label, _, d = item.rpartition("=")
            with open(os.path.join(d, "results.json")) as f:
                named.append((label or d, json.load(f)))
        print("\n".join(compare_lstms(named)))
        return 0
    if a.from_run:
        take_run(a.from_run, a.root)
    with open(os.path.join(a.root, a.results)) as f:
        res = json.load(f)
    stale = []
    for page in PAGES:
        path = os.path.join(a.root, page)
        with open(path) as f:
            text = f.read()
        new = render(text, res)
        if new != text:
            stale.append(page)
            if not a.check:
                with open(path, "w") as f:
                    f.write(new)
    if a.check and stale:
        print(f"stale: {', '.join(stale)} (python -m jax4wis.apps.tables)", file=sys.stderr)
        return 1
    print(("rewrote " + ", ".join(stale)) if stale else "up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
