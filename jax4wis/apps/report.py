"""``report.md`` of ``jax4wis reproduce``: our numbers beside the paper's, and sentences
about the paper's claims written from the results and their flags.

A comparison of maximum departures means nothing once a run has left the road (a run
stops there, so its departure stops at the edge) or hit the obstacle, so every sentence
first reads each run's outcome (``outcome``) and says plainly when a run failed; a claim
is said to hold only when the runs it compares both stayed on the road and cleared the
obstacle.
"""

from __future__ import annotations

import numpy as np

from jax4wis.params import WHEELS

#: [s] control period of the logged runs (the metrics' frozen-step counts are in these)
DT = 0.01


def _fmt(v, nd=2):
    return "n/a" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def outcome(m) -> str:
    """One run's outcome in words: 'non-finite', 'hit the obstacle', 'left the road',
    both, or 'stayed on the road and cleared the obstacle'."""
    if m is None:
        return "non-finite"
    bad = [w for w, k in (("hit the obstacle", "collision"), ("left the road", "left_road"))
           if m[k]]
    return " and ".join(bad) if bad else "stayed on the road and cleared the obstacle"


def clean(m) -> bool:
    """Whether a run stayed on the road, cleared the obstacle and stayed finite."""
    return m is not None and not (m["collision"] or m["left_road"])


def stop_time(m, seconds):
    """[s] when a run that left the road was stopped (None: it was not)."""
    if m is None or not m.get("frozen_off_road_steps"):
        return None
    return seconds - m["frozen_off_road_steps"] * DT


def _said(name, m, seconds):
    """'with the EKF the car left the road (stopped at 4.2 s)' and the like."""
    t = stop_time(m, seconds)
    return f"with {name} the car {outcome(m)}" + (f" (stopped at {t:.1f} s)" if t else "")


def _mean(d):
    return float(np.mean(list(d.values())))


def _wins(ml, me):
    """Channels (of 8) where the LSTM's RMSE is below the EKF's."""
    return sum(ml[k][w] < me[k][w] for k in ("rmse_fx_N", "rmse_fy_N") for w in WHEELS)


def table_iii_holds(ml, me):
    """Whether the LSTM's RMSE is below the EKF's in a majority (5 or more) of the 8
    channels: True, False, or None (cannot be tested: a run failed or stopped early, and
    RMSEs over different windows are not compared)."""
    return _wins(ml, me) >= 5 if clean(ml) and clean(me) else None


def tracking_verdict(ml, me) -> str:
    """'holds', 'does not hold' or 'cannot be tested' (``tracking_claim``); a non-finite
    run (None) counts as failed."""
    if clean(ml) and clean(me):
        return "holds" if ml["max_departure_m"] < me["max_departure_m"] else "does not hold"
    if clean(ml):
        return "holds"
    return "does not hold" if clean(me) else "cannot be tested"


def table_iii_claim(ps, P, seconds) -> list[str]:
    """The paper's first claim: the LSTM estimates the tire forces better than the EKF
    (Table III: lower RMSE in 6 of 8 channels)."""
    me, ml = ps.get("4wisd-dyc/ekf"), ps.get("4wisd-dyc/lstm")
    if me is None or ml is None:
        return []
    wins = _wins(ml, me)
    fy_l, fy_e = _mean(ml["rmse_fy_N"]), _mean(me["rmse_fy_N"])
    verdict = {True: "holds", False: "does not hold", None: "cannot be tested"}[
        table_iii_holds(ml, me)]
    pl, pe = (_mean(dict(enumerate(P["table_iii_rmse_N"][e]["fy"]))) for e in ("lstm", "ekf"))
    out = [f"The paper's claim that the LSTM estimates the tire forces better than the EKF "
           f"(Table III: lower RMSE in 6 of 8 channels; we ask 5 of 8) {verdict}"
           f" here: the LSTM is below the EKF in {wins} of 8 channels, mean Fy RMSE "
           f"{fy_l:.0f} N against {fy_e:.0f} N (paper {pl:.0f} N against {pe:.0f} N)."]
    stopped = [(n, m) for n, m in (("the EKF", me), ("the LSTM", ml))
               if stop_time(m, seconds) is not None]
    for n, m in stopped:
        out.append(f"The RMSEs of {n}'s run are over its {m['rmse_steps']} steps before it "
                   f"left the road at {stop_time(m, seconds):.1f} s.")
    return out


def tracking_claim(ps, seconds) -> list[str]:
    """The paper's second claim (Section V-B): 4WISD-DYC tracks better with the LSTM
    than with the EKF (paper 0.32 m against 1.28 m). Holds only if the LSTM run stayed
    on the road and cleared the obstacle and departed less than the EKF run, or the EKF
    run failed where the LSTM run did not."""
    if "4wisd-dyc/ekf" not in ps or "4wisd-dyc/lstm" not in ps:
        return []
    me, ml = ps["4wisd-dyc/ekf"], ps["4wisd-dyc/lstm"]
    head = "The paper's claim that 4WISD-DYC tracks better with the LSTM than with the EKF"
    verdict = tracking_verdict(ml, me)
    if clean(ml) and clean(me):
        dep = (f"max departure {ml['max_departure_m']:.2f} m against "
               f"{me['max_departure_m']:.2f} m; paper 0.32 m and 1.28 m")
        return [f"{head} {verdict} here: both runs stayed on the road and cleared the "
                f"obstacle ({dep})."]
    said = f"{_said('the LSTM', ml, seconds)}, {_said('the EKF', me, seconds)}"
    return [f"{head} {verdict} here: {said}"
            + (" (failed runs are not compared by their departures)."
               if verdict == "cannot be tested" else ".")]


def noise_claims(ps, nc, seconds) -> list[str]:
    """The noise cases' outcomes per estimator, and the paper's noise claim (Fig. 16: the
    LSTM is the more noise-sensitive estimator), read from case 2's mean Fy relative
    error (eq. 58)."""
    out = []
    for est, cases in nc.items():
        parts = []
        for case in ("case1", "case2"):
            m = cases.get(case, {}).get("metrics")
            if case in cases:
                parts.append(f"{case.replace('case', 'case ')} {outcome(m)}"
                             + (f" ({m['max_departure_m']:.2f} m)" if m else ""))
        if parts:
            out.append(f"With {est.upper()} forces and sensor noise the car: "
                       + "; ".join(parts) + ".")
    try:
        re_l = _mean(nc["lstm"]["case2"]["relative_error_fy"])
        re_e = _mean(nc["ekf"]["case2"]["relative_error_fy"])
    except KeyError:
        return out
    holds = re_l > re_e
    out.append(f"The paper's claim that the LSTM is more sensitive to sensor noise than the "
               f"EKF (Fig. 16) {'holds' if holds else 'does not hold'} here: case-2 mean Fy "
               f"relative error {re_l:.3f} (LSTM) against {re_e:.3f} (EKF).")
    return out


def _sp(d, nd=2, unit=""):
    """'0.31 [0.25-0.40]' of a ``reproduce.spread`` dict."""
    if d is None:
        return "n/a"
    return f"{d['median']:.{nd}f}{unit} [{d['min']:.{nd}f}-{d['max']:.{nd}f}]"


def seed_claims(res) -> list[str]:
    """The paper's three claims judged for each trained LSTM, and the verdict of the
    median: a claim holds over seeds when it holds for more than half of them."""
    sd = res.get("lstm_seeds")
    me = res["paper_scene"].get("4wisd-dyc/ekf")
    if not sd or me is None:
        return []
    per = sd["per_seed"]
    n = len(per)
    # per network: True (holds), False (does not), None (cannot be tested: a run failed)
    t3 = [table_iii_holds(p["paper_scene"], me) for p in per]
    tr = [{"holds": True, "does not hold": False}.get(tracking_verdict(p["paper_scene"], me))
          for p in per]
    out = [f"Over the {n} trained LSTMs (training seeds {res['lstm'].get('seeds')}): the "
           f"Table III claim {_tally(t3)}; the tracking claim {_tally(tr)}."]
    e2 = res["noise_cases"].get("ekf", {}).get("case2", {})
    ne = e2.get("relative_error_fy")
    if ne:
        nz = []
        for p in per:
            c2 = p["noise_cases"].get("case2", {})
            ok = clean(c2.get("metrics")) and clean(e2.get("metrics")) and "relative_error_fy" in c2
            nz.append(_mean(c2["relative_error_fy"]) > _mean(ne) if ok else None)
        out.append(f"The noise claim (the LSTM more sensitive than the EKF) {_tally(nz)}.")
    return out


def _tally(vs) -> str:
    """'holds for 2 of 3, does not for 1 (holds over seeds)' of per-network verdicts
    (None: cannot be tested): over seeds it holds, or does not, for more than half."""
    n, k, no = len(vs), vs.count(True), vs.count(False)
    over = "holds" if 2 * k > n else "does not hold" if 2 * no > n else "is undecided"
    u = n - k - no
    return (f"holds for {k} of {n}, does not for {no}"
            + (f", cannot be tested for {u}" if u else "") + f" ({over} over seeds)")


def seeds_table(res) -> list[str]:
    """Median [min-max] over the trained LSTMs of the paper-scene, noise and sweep numbers."""
    sd = res.get("lstm_seeds")
    if not sd:
        return []
    o = sd["over_seeds"]
    p, n = o["paper_scene"], len(sd["per_seed"])
    lines = [f"## The LSTM over {n} training seeds (median [min-max])", "",
             "| quantity | LSTM |", "| --- | --- |",
             f"| paper scene: max departure [m] | {_sp(p['max_departure_m'])} |",
             f"| paper scene: runs that left the road or hit the obstacle | "
             f"{p['failed_runs']} of {n} |",
             f"| paper scene: max side-slip error [deg] | {_sp(p['max_beta_error_deg'])} |"]
    for f, name in (("rmse_fx_N", "Fx"), ("rmse_fy_N", "Fy")):
        for w in WHEELS:
            lines.append(f"| paper scene: {name} RMSE {w} [N] | {_sp(p[f][w], 0)} |")
    for case, c in o["noise_cases"].items():
        lines += [f"| {case}: max departure [m] | {_sp(c['max_departure_m'])} |",
                  f"| {case}: runs that left the road or hit the obstacle | "
                  f"{c['failed_runs']} of {n} |",
                  f"| {case}: mean Fy relative error | {_sp(c['mean_relative_error_fy'], 3)} |"]
    names = {"on_road_no_collision_rate": "on road, no collision",
             "collision_rate": "collision", "left_road_rate": "left road",
             "median_max_departure_m": "median max departure [m]"}
    for k, v in o["sweep_feasible"].items():
        lines.append(f"| sweep, feasible (case 1): {names[k]} | {_sp(v, 3)} |")
    rep = res["lstm"].get("representative")
    lines += ["", f"The other tables and the figures show the median network (by paper-scene "
              f"departure; seed {res['lstm']['seeds'][rep]})." if rep is not None else ""]
    return lines


def sideslip_table(res) -> list[str]:
    """The paper scene with the LSTM's forces: the side-slip observer (the default) against
    the paper's eq. 21-22 integration, noise-free and case 1 (median [min-max] over the
    trained networks)."""
    sl = res.get("sideslip_lstm")
    if not sl:
        return []
    n = len(sl["per_seed"])
    lines = [f"## Side-slip estimate, paper scene, LSTM forces (median [min-max] of {n})", "",
             "The DYC and the MPC are fed side-slip from the estimated forces: by the "
             "observer (the default, eq. 21 pulled toward the axles' linear-tire side-slip) "
             "or by eq. 21-22 integrated open loop, as the paper does (`LoopConfig.sideslip`; "
             "here one batch, `Scenario.sideslip_scale` 0).", "",
             "| side-slip | noise | max departure [m] | max side-slip error [deg] | runs that "
             "left the road or hit the obstacle |", "| --- | --- | ---: | ---: | ---: |"]
    for mode, name in (("observer", "observer (default)"), ("integrate", "eq. 21-22 (paper)")):
        for case, noise in (("case0", "none"), ("case1", "case 1")):
            o = sl["over_seeds"][mode][case]
            lines.append(f"| {name} | {noise} | {_sp(o['max_departure_m'])} | "
                         f"{_sp(o['max_beta_error_deg'])} | {o['failed_runs']} of {n} |")
    return lines


def paper_scene_failures(ps, seconds) -> list[str]:
    """A sentence for every paper-scene run that failed (or none)."""
    bad = [(k, m) for k, m in ps.items() if not clean(m)]
    if not bad:
        return [f"Every one of the {len(ps)} paper-scene runs stayed on the road and cleared "
                "the obstacle."]
    return [f"On the paper scene {k} {outcome(m)}"
            + (f" (stopped at {stop_time(m, seconds):.1f} s)" if stop_time(m, seconds) else "")
            + "." for k, m in bad]


def _count(rate, n):
    return "n/a" if rate is None else f"{round(rate * n)}/{n}"


def sweep_sentences(sweep) -> list[str]:
    """What the sweep's feasible scenes say, in counts."""
    out = []
    for key, sw in sweep.items():
        f = sw["summary"]["feasible"]
        n = f["runs"]   # every rate is over all runs, a non-finite one off the road
        if n <= 0:
            continue
        col, off = round(f["collision_rate"] * n), round(f["left_road_rate"] * n)
        ok = round(f["on_road_no_collision_rate"] * n)
        dep = f["median_max_departure_m"]
        out.append(f"{key}: of {n} feasible scenes, {ok} on the road and clear of the obstacle"
                   f" ({100 * ok / n:.1f} %), {col} hit the obstacle, {off} left the road"
                   + (f" ({f['nonfinite_runs']} of them non-finite)" if f["nonfinite_runs"]
                      else "")
                   + ("" if dep is None else f"; median max departure {dep:.2f} m") + ".")
    return out


def _table_iii(ps, P):
    lines = ["| estimator | " + " | ".join(f"Fx {w}" for w in WHEELS) + " | "
             + " | ".join(f"Fy {w}" for w in WHEELS) + " | run |", "| --- |" + " ---: |" * 8
             + " --- |"]
    for est in ("ekf", "ekf-mf", "lstm", "none", "oracle"):
        if f"4wisd-dyc/{est}" not in ps:
            continue
        m = ps[f"4wisd-dyc/{est}"]
        if m is None:
            lines.append(f"| {est} (ours) | non-finite run |" + " |" * 8)
            continue
        vals = [m["rmse_fx_N"][w] for w in WHEELS] + [m["rmse_fy_N"][w] for w in WHEELS]
        lines.append(f"| {est} (ours) | " + " | ".join(f"{v:.0f}" for v in vals)
                     + f" | {outcome(m)} |")
    for est in ("ekf", "lstm"):
        t = P["table_iii_rmse_N"][est]
        lines.append(f"| {est} (paper) | " + " | ".join(f"{v:.1f}" for v in t["fx"] + t["fy"])
                     + " | stayed on the road |")
    return lines


def _paths_table(ps, P):
    lines = ["| controller / estimator | outcome | max departure [m] | ratio to reference "
             "peak | min clearance [m] | phase area [rad^2/s] | max side-slip error [deg] | "
             "QP not converged |", "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for k, m in ps.items():
        if m is None:
            lines.append(f"| {k} | non-finite | | | | | | |")
            continue
        lines.append(f"| {k} | {outcome(m)} | {m['max_departure_m']:.2f} | "
                     f"{m['departure_ratio']:.2f} | {m['min_obstacle_clearance_m']:.2f} | "
                     f"{m['phase_area_rad2_s']:.4f} | {_fmt(m.get('max_beta_error_deg'))} | "
                     f"{m['qp_not_converged_steps']} |")
    for e in ("ekf", "lstm"):
        lines.append(f"| paper 4WISD-DYC / {e.upper()} | stayed on the road | "
                     f"{P['max_departure_m'][e]} | {P['departure_ratio'][e]} | | | | |")
    return lines


def _noise_table(nc):
    lines = ["| estimator | case | outcome | max departure [m] | mean rel. error Fx | "
             "mean rel. error Fy | max side-slip error [deg] |",
             "| --- | --- | --- | ---: | ---: | ---: | ---: |"]
    for est, cases in nc.items():
        for case, e in cases.items():
            m = e["metrics"]
            if m is None:
                lines.append(f"| {est} | {case} | non-finite | | | | |")
                continue
            rx = _mean(e["relative_error_fx"]) if "relative_error_fx" in e else None
            ry = _mean(e["relative_error_fy"]) if "relative_error_fy" in e else None
            lines.append(f"| {est} | {case} | {outcome(m)} | {m['max_departure_m']:.2f} | "
                         f"{_fmt(rx, 3)} | {_fmt(ry, 3)} | "
                         f"{_fmt(m.get('max_beta_error_deg'))} |")
    return lines


def _sweep_table(sweep):
    lines = ["| controller / estimator | scenes | feasible | collision (feasible) | "
             "left road (feasible) | on road, no collision (feasible) | median max "
             "departure (feasible) [m] | collision (all) | left road (all) |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for key, sw in sweep.items():
        s, f = sw["summary"], sw["summary"]["feasible"]
        nf, na = f["runs"], s["runs"]   # rates over all runs (metrics.summarize)
        lines.append(f"| {key} | {s['runs']} | {f['runs']} | {_count(f['collision_rate'], nf)} | "
                     f"{_count(f['left_road_rate'], nf)} | "
                     f"{_count(f['on_road_no_collision_rate'], nf)} | "
                     f"{_fmt(f['median_max_departure_m'])} | {_count(s['collision_rate'], na)} | "
                     f"{_count(s['left_road_rate'], na)} |")
    return lines


def tuning_sentence(lstm: dict) -> str:
    """What the GP-EI stage did and found (``results["lstm"]["tuning"]``)."""
    t = lstm["tuning"]
    par = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                    for k, v in sorted(t["best_params"].items()))
    return (f"Hyperparameters tuned by GP-EI (the paper's Section II-B, Fig. 7): "
            f"{t['trials']} trials over the {t['space']} space ({t['initial_trials']} "
            f"quasi-random, then GP-EI proposals; {t['failed_trials']} failed), each a "
            f"training scored by its best validation RMSE; the best, "
            f"{t['best_val_rmse_N']:.1f} N at trial {t['best_trial'] + 1}: {par}. Every "
            "seed was trained with that configuration" + (
                "." if t["space"] == "paper" else
                f" for {lstm['train_config']['max_epochs']} epochs instead of the trials' "
                f"{t['trial_epochs']} (shortened trainings, so that the stage fits the main "
                "job), its learning-rate drops stretched to match."))


def report(res, figures=()) -> str:
    """report.md from the results dict (``reproduce.run``'s) and the figures written
    (``plots.reproduce_figures``'s list of {file, title, paper}), each embedded."""
    P, ps, nc = res["paper"], res["paper_scene"], res["noise_cases"]
    seconds = res["config"]["seconds"]
    lstm = res.get("lstm") or {}
    lines = ["# jax4wis reproduce: report", "",
             "Paper: Lim et al., path tracking with 4WIS MPC + DYC and LSTM/EKF tire-force "
             "estimators on a mu 0.85 -> 0.2 -> 0.85 road (CarSim). Ours: our own truth plant "
             "(jax4wis/vehicle.py), the settings in results.json `config`. Our numbers will "
             "not equal the paper's; they are what we measured. A run stops when the car "
             "leaves the road: its departure then stops at the edge and its force RMSEs are "
             "over the steps before the stop.", ""]
    if lstm:
        n = len(lstm.get("seeds") or [None])
        inputs = {"imu": "the paper's five IMU signals",
                  "extended": "the IMU signals, ax, ay, vx, the wheel speeds and the last "
                              "steer and torque commands"}.get(lstm.get("inputs"))
        lines += [f"LSTM: {lstm.get('source', '?')}" + (f" ({lstm['path']})" if "path" in lstm
                                                        else "")
                  + (f", inputs {lstm['inputs']} ({inputs})" if inputs else "")
                  + (f", trained with Table VI case-{lstm['train_noise_case']} noise on its "
                     "inputs" if lstm.get("train_noise_case") else "")
                  + ("; one trained network is one sample." if n == 1 else
                     f"; {n} networks trained with different seeds: the claims below are "
                     "judged on each, and the other tables show the median one."), ""]
        if lstm.get("tuning"):
            lines += [tuning_sentence(lstm), ""]
    lines += ["## The paper's claims", ""]
    claims = (table_iii_claim(ps, P, seconds) + tracking_claim(ps, seconds)
              + noise_claims(ps, nc, seconds))
    if res.get("lstm_seeds"):   # the claims above are the median network's; then over all
        claims = [f"Median network: {c[0].lower()}{c[1:]}" if "LSTM" in c else c
                  for c in claims] + seed_claims(res)
    lines += [f"- {c}" for c in claims or ["(the EKF and LSTM runs were not made)"]]
    if res.get("lstm_seeds"):
        lines += ["", *seeds_table(res)]
    lines += ["", "## Tire-force RMSE [N], paper scene, 4WISD-DYC (Table III)", ""]
    lines += _table_iii(ps, P)
    mp, ml = ps.get("4wisd-dyc/ekf-mf"), ps.get("4wisd-dyc/lstm")
    if mp and ml:
        wins = sum(ml[k][w] < mp[k][w] for k in ("rmse_fx_N", "rmse_fy_N") for w in WHEELS)
        lines += ["", f"Against the EKF's peer with a Magic Formula tire (`ekf-mf`, the "
                  f"plant's tire at the friction the DYC is given, here the true one): the "
                  f"LSTM is below it in {wins} of 8 channels; mean Fy RMSE "
                  f"{_mean(ml['rmse_fy_N']):.0f} N (LSTM) against {_mean(mp['rmse_fy_N']):.0f} N."]
    lines += ["", "## Path tracking, paper scene", ""] + _paths_table(ps, P)
    lines += ["", *paper_scene_failures(ps, seconds), "",
              "Side-slip error: the largest |beta_hat - beta| before a stop; the EKFs have "
              "their own vy, the LSTM and `none` the side-slip observer "
              "(`LoopConfig.sideslip`, docs/design.md section 4); oracle is exact."]
    side = sideslip_table(res)
    lines += ["", *side] if side else []
    lines += ["", "## Sensor noise (Tables V, VI; eq. 58 relative error to the noise-free run)",
              ""] + _noise_table(nc) + [""]
    lines += ["## Monte Carlo sweep (speed 40-120 km/h, obstacle 30-100 m, low-mu patch "
              "0.1-0.85 before, over or after it, a quarter split-mu; case-1 noise for the "
              "EKFs and the LSTM)", "",
              "A scene is feasible when a point mass at the friction limit of the road ahead, "
              "at constant speed, can reach the passing offset (0.3 m margin) before the "
              "obstacle without leaving the road (controller-free, jax4wis/feasibility.py). "
              "Rates and counts are over all runs; a run that went non-finite counts as "
              "having left the road.", ""] if res["sweep"] else []
    if res["sweep"]:
        lines += _sweep_table(res["sweep"]) + [""]
        lines += [f"- {s}" for s in sweep_sentences(res["sweep"])]
    if figures:
        lines += ["", "## Figures", ""]
        for f in figures:
            tag = f"{f['paper']} analogue: " if f.get("paper") else ""
            lines += [f"**{tag}{f['title']}**", "", f"![{f['title']}]({f['file']})", ""]
    return "\n".join(lines).replace("\n\n\n", "\n\n") + "\n"
