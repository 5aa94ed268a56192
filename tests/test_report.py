"""report.md's sentences on synthetic results: a run that left the road or hit the
obstacle is said so and never counted as agreeing with the paper; counts and figures."""

import copy

from jax4wis.apps import report as rp
from jax4wis.apps.reproduce import PAPER
from jax4wis.params import WHEELS


def _m(dep=0.3, left=False, hit=False, fy=200.0, fx=100.0, frozen=0):
    return {"collision": hit, "left_road": left, "max_departure_m": dep,
            "departure_ratio": dep / 4.0, "min_obstacle_clearance_m": 0.6,
            "phase_area_rad2_s": 0.02, "max_beta_error_deg": 0.5,
            "qp_not_converged_steps": 0, "frozen_off_road_steps": frozen,
            "rmse_steps": 1000 - frozen, "rmse_fx_N": dict.fromkeys(WHEELS, fx),
            "rmse_fy_N": dict.fromkeys(WHEELS, fy)}


def _res(lstm, ekf, noise=None, sweep=None):
    return {"paper": PAPER, "config": {"seconds": 10.0}, "lstm": {"source": "shipped"},
            "paper_scene": {"4wisd-dyc/oracle": _m(0.2, fy=0.0, fx=0.0),
                            "4wisd-dyc/ekf": ekf, "4wisd-dyc/lstm": lstm},
            "noise_cases": noise or {}, "sweep": sweep or {}}


def _tracking(res):
    return " ".join(rp.tracking_claim(res["paper_scene"], 10.0))


def test_a_run_that_left_the_road_is_never_called_agreeing():
    # the LSTM run departs less only because it stopped at the edge
    res = _res(lstm=_m(0.1, left=True, frozen=600), ekf=_m(0.5))
    s = _tracking(res)
    assert "does not hold" in s and "left the road (stopped at 4.0 s)" in s
    text = rp.report(res)
    assert "left the road" in text and "holds here: both" not in text


def test_tracking_claim_on_clean_and_failed_runs():
    assert "holds here: both runs stayed" in _tracking(_res(_m(0.2), _m(0.5)))
    assert "does not hold here: both" in _tracking(_res(_m(0.6), _m(0.5)))
    s = _tracking(_res(_m(0.2), _m(0.1, hit=True)))
    assert s.split(":")[0].endswith("holds here") and "EKF the car hit the obstacle" in s
    s = _tracking(_res(_m(0.1, hit=True), _m(0.1, left=True, frozen=100)))
    assert "cannot be tested" in s and "not compared" in s
    s = _tracking(_res(None, _m(0.5)))   # a non-finite run counts as failed
    assert "does not hold here" in s and "LSTM the car non-finite" in s
    assert "holds here" in _tracking(_res(_m(0.5), None))


def test_table_iii_claim_counts_channels_and_says_when_rmse_stops():
    ps = _res(lstm=_m(fy=150.0, fx=120.0), ekf=_m(fy=300.0, fx=100.0))["paper_scene"]
    s = rp.table_iii_claim(ps, PAPER, 10.0)
    # Fy lower on 4 wheels, Fx higher on 4: 4 of 8 is not a majority
    assert "does not hold" in s[0] and "4 of 8" in s[0] and "150 N against 300 N" in s[0]
    assert "paper 243 N against 741 N" in s[0]
    ps["4wisd-dyc/lstm"]["rmse_fx_N"]["FL"] = 50.0
    assert "holds here" in rp.table_iii_claim(ps, PAPER, 10.0)[0]
    # a run that stopped early: its RMSE covers another window, so no verdict
    ps["4wisd-dyc/ekf"] = _m(fy=300.0, fx=100.0, left=True, frozen=250)
    s = rp.table_iii_claim(ps, PAPER, 10.0)
    assert "cannot be tested here" in s[0]
    assert "750 steps before it left the road at 7.5 s" in s[1]


def test_noise_claim_and_outcomes():
    def case(dep, rel, left=False):
        return {"metrics": _m(dep, left=left), "relative_error_fx": dict.fromkeys(WHEELS, rel),
                "relative_error_fy": dict.fromkeys(WHEELS, rel)}
    noise = {"ekf": {"case1": case(0.4, 0.5), "case2": case(0.5, 0.9, left=True)},
             "lstm": {"case1": case(0.2, 0.1), "case2": case(0.3, 0.2)}}
    s = rp.noise_claims({}, noise, 10.0)
    assert "case 2 left the road" in s[0] and "case 1 stayed on the road" in s[0]
    assert "does not hold here: case-2 mean Fy relative error 0.200 (LSTM) against 0.900" in s[-1]
    noise["lstm"]["case2"] = case(0.3, 1.5)
    assert " holds here" in rp.noise_claims({}, noise, 10.0)[-1]


def test_sweep_counts_and_every_figure_embedded():
    feas = {"runs": 20, "nonfinite_runs": 0, "collision_rate": 0.1, "left_road_rate": 0.05,
            "on_road_no_collision_rate": 0.85, "median_max_departure_m": 0.21}
    sweep = {"4wisd-dyc/oracle": {"summary": {**copy.deepcopy(feas), "runs": 24,
                                              "feasible": feas}}}
    figs = [{"file": "fig12_paths.png", "title": "paths", "paper": "Fig. 12"},
            {"file": "yaw_rate.png", "title": "yaw rate", "paper": ""}]
    text = rp.report(_res(_m(0.2), _m(0.5), sweep=sweep), figs)
    assert "of 20 feasible scenes, 17 on the road and clear of the obstacle (85.0 %), " \
           "2 hit the obstacle, 1 left the road" in text
    assert "| 2/20 | 1/20 | 17/20 |" in text
    assert "![paths](fig12_paths.png)" in text and "![yaw rate](yaw_rate.png)" in text
    assert "Fig. 12 analogue" in text


def test_paper_scene_failures_list_every_failed_run():
    ps = {"fws/ekf": _m(left=True, frozen=300), "4wis/ekf": _m(hit=True), "4wis/lstm": _m()}
    s = rp.paper_scene_failures(ps, 10.0)
    assert s == ["On the paper scene fws/ekf left the road (stopped at 7.0 s).",
                 "On the paper scene 4wis/ekf hit the obstacle."]
    assert "Every one of the 1" in rp.paper_scene_failures({"a": _m()}, 10.0)[0]


def test_claims_over_seeds_count_each_network_and_the_table_gives_median_and_range():
    from jax4wis.apps import reproduce

    lstms = [_m(0.2, fy=150.0, fx=50.0), _m(0.1, left=True, frozen=500, fy=900.0),
             _m(0.3, fy=120.0, fx=60.0)]
    seeds = [{"paper": m, "noise": {1: _m(0.4), 2: _m(0.5, fy=2 * m["rmse_fy_N"]["FL"])},
              "sweep": [m, _m(0.2)]} for m in lstms]
    specs, labels = [{"mu_low": 0.3}, {"mu_low": 0.5}], [{"feasible": True}] * 2
    sd = reproduce.over_seeds(seeds, specs, labels)
    o = sd["over_seeds"]
    assert o["paper_scene"]["max_departure_m"] == {"median": 0.2, "min": 0.1, "max": 0.3,
                                                   "n": 3}
    assert o["paper_scene"]["failed_runs"] == 1
    assert o["paper_scene"]["rmse_fy_N"]["RR"]["median"] == 150.0
    # case 2's Fy RMSE doubles the seed's noise-free one: relative error 1 for each
    assert o["noise_cases"]["case2"]["mean_relative_error_fy"]["median"] == 1.0
    assert o["sweep_feasible"]["left_road_rate"] == {"median": 0.0, "min": 0.0, "max": 0.5,
                                                      "n": 3}
    assert reproduce.median_index(lstms) == 2   # the failed run ranks last: 0.2, 0.3, fail
    res = _res(lstm=lstms[2], ekf=_m(0.25, fy=300.0, fx=100.0))
    res["lstm"] = {"source": "trained", "seeds": [0, 1, 2], "representative": 2}
    res["lstm_seeds"] = sd
    res["noise_cases"] = {"ekf": {"case2": {"metrics": _m(0.4),
                                            "relative_error_fx": dict.fromkeys(WHEELS, 0.5),
                                            "relative_error_fy": dict.fromkeys(WHEELS, 0.5)}}}
    s = " ".join(rp.seed_claims(res))
    # Table III: seeds 0 and 2 beat the EKF in all 8 channels; seed 1 left the road
    assert "Table III claim holds for 2 of 3, does not for 0, cannot be tested for 1 " \
           "(holds over seeds)" in s
    # tracking: seed 0 0.2 < 0.25 holds; seed 1 left the road: does not; seed 2 0.3: not
    assert "tracking claim holds for 1 of 3, does not for 2 (does not hold over" in s
    assert "noise claim (the LSTM more sensitive than the EKF) holds for 3 of 3" in s
    assert rp._tally([True, None, None]) == ("holds for 1 of 3, does not for 0, cannot be "
                                             "tested for 2 (is undecided over seeds)")
    text = rp.report(res)
    assert "| paper scene: max departure [m] | 0.20 [0.10-0.30] |" in text
    assert "| paper scene: runs that left the road or hit the obstacle | 1 of 3 |" in text
    assert "median network (by paper-scene departure; seed 2)" in text


def test_the_tuning_stage_is_said_with_its_numbers():
    res = _res(lstm=_m(0.2), ekf=_m(0.5))
    res["lstm"] = {"source": "tuned", "seeds": [0, 1, 2], "train_config": {"max_epochs": 15},
                   "tuning": {
        "trials": 10, "initial_trials": 4, "failed_trials": 1, "space": "quick", "trial_epochs": 3,
        "best_trial": 6, "best_val_rmse_N": 181.04,
        "best_params": {"mini_batch_size": 12, "initial_learning_rate": 0.00412}}}
    text = rp.report(res)
    assert ("10 trials over the quick space (4 quasi-random, then GP-EI proposals; 1 "
            "failed)") in text
    assert "181.0 N at trial 7: initial_learning_rate 0.00412, mini_batch_size 12." in text
    assert "for 15 epochs instead of the trials' 3" in text and "3 networks trained" in text
