"""The shipping rule on the committed accuracy results: it reproduces the model card's decisions."""

import copy
import json

import pytest

from macformer.benchmarks import release_rule
from macformer.benchmarks.release_rule import RESULTS, decide, goal_rule, trajectory_rule


RELEASE_7860D2D = "accuracy_deploy_v6.json"  # the release (git 7860d2d) the candidates of sessions 15-21 were decided against
RELEASE_FFB3E2D = "accuracy_deploy_v7.json"  # the release (git ffb3e2d) the candidates of sessions 22-27 were decided against
RELEASE_STAY = "accuracy_deploy_v8.json"  # the release of session 27 (ffb3e2d's weights with the stay mode), sessions 28-29
RELEASE_WISE = "accuracy_deploy_v9.json"  # the release of session 29 (RELEASE_STAY interpolated with r27/r28), sessions 29-43
# The release of session 43 (the mixture P2); the session that replaces it keeps this file under a versioned name (as
# accuracy_deploy_v9.json) and points here.
RELEASE_POOLED = "accuracy.json"


def _report(name: str) -> dict:
    return json.loads((RESULTS / name).read_text())


def _decide(names: tuple[str, ...], release: str) -> tuple[str | None, dict]:
    """The rule on the committed candidates `results/accuracy_candidate_<name>.json` against the release file."""
    return decide({name: _report(f"accuracy_candidate_{name}.json") for name in names}, _report(release))


def _failed(clauses) -> list[str]:
    return [clause.name for clause in clauses if not clause.passed]


def _rejected(name: str) -> tuple[tuple[list, float], tuple[list, float]]:
    """(clauses, mean ratio) of the goal rule and of the trajectory rule for one committed candidate that does not
    replace the release of RELEASE_WISE."""
    pick, verdicts = _decide((name,), RELEASE_WISE)
    assert pick is None
    return verdicts["goal rule (session 14)"][name], verdicts["trajectory rule (session 10)"][name]


def _assert_same_best_of_six(start_file: str, retrained_file: str) -> None:
    """Every row's minFDE6 equal in the two files: a ranking re-trained alone leaves the trajectories frozen (equal up
    to float rounding, another session's threads)."""
    start, retrained = release_rule.model_rows(_report(start_file)), release_rule.model_rows(_report(retrained_file))
    for row in retrained:
        assert abs(retrained[row]["model"]["minFDE6"] - start[row]["model"]["minFDE6"]) < 1e-6, (retrained_file, row)


def _scaled(report: dict, factor: float) -> dict:
    """The report with the model's minFDE1 and minFDE6 times factor on every row (baselines unchanged)."""
    scaled = copy.deepcopy(report)
    for result in scaled["sets"].values():
        model = next(name for name in result["results"] if not name.startswith("baseline:"))
        for metric in ("minFDE1", "minFDE6"):
            result["results"][model][metric] *= factor
    return scaled


def _assert_same_results(shipped_file: str, candidate_file: str, rows: tuple[str, ...] | None = None, rel: float = 0.0) -> None:
    """Every row's (or only `rows`') metrics, model and baselines, equal in the two files (the timings aside), or
    within `rel` of each other (files measured sessions apart differ by float rounding)."""
    shipped, candidate = release_rule.model_rows(_report(shipped_file)), release_rule.model_rows(_report(candidate_file))
    for row, results in shipped.items():
        if rows is not None and row not in rows:
            continue
        for name, metrics in results.items():
            expected = {k: v for k, v in metrics.items() if k != "seconds_per_scenario"}
            assert {k: v for k, v in candidate[row][name].items() if k != "seconds_per_scenario"} == \
                (pytest.approx(expected, rel=rel) if rel else expected), (row, name)


def test_session_15_candidates_fail_for_the_reasons_the_model_card_gives():
    release = release_rule.model_rows(_report(RELEASE_7860D2D))
    r17 = release_rule.model_rows(_report("accuracy_candidate_r17.json"))
    # r17 beats cv on all four real rows but its US-101 scored best of six is 1.4 % worse (limit 1 %).
    assert _failed(goal_rule(r17, release)[0]) == ["minFDE6 on lankershim-scored and us101-scored at most 1% worse"]
    r15 = release_rule.model_rows(_report("accuracy_candidate_r15.json"))
    # r15: the Lankershim focal best of six 5.5 % worse (limit 5 %).
    assert _failed(goal_rule(r15, release)[0]) == ["minFDE6 on lankershim-focal and us101-focal at most 5% worse"]
    names = ("r17", "r18", "r17_r18_average", "r17_r18_release_average")
    pick, _ = _decide(names, RELEASE_7860D2D)
    assert pick is None


def test_session_21_ships_the_average_of_r23_and_r24_for_the_reasons_the_model_card_gives():
    release = release_rule.model_rows(_report(RELEASE_7860D2D))
    r23 = release_rule.model_rows(_report("accuracy_candidate_r23.json"))
    # r23: the Lankershim focal best of six 5.7 % worse (limit 5 %), every other clause of both rules passes.
    assert _failed(goal_rule(r23, release)[0]) == ["minFDE6 on lankershim-focal and us101-focal at most 5% worse"]
    assert _failed(trajectory_rule(r23, release)[0]) == ["minFDE6 on lankershim-focal and us101-focal at most 5% worse"]
    names = ("r23", "r24", "r23_r24_average", "r23_r24_release_average")
    pick, verdicts = _decide(names, RELEASE_7860D2D)
    assert pick == "r23_r24_average"
    clauses, mean = verdicts["goal rule (session 14)"]["r23_r24_average"]
    assert not _failed(clauses) and abs(mean - 0.9828) < 5e-5
    # The average with the release: its freeway scored top mode is level with cv's, not below.
    assert _failed(verdicts["goal rule (session 14)"]["r23_r24_release_average"][0]) == ["minFDE1 below cv on all four real rows"]


def test_session_22_candidates_all_fail_and_the_release_stands():
    names = ("r25", "r26", "r25_r26_average", "r25_r26_release_average")
    pick, verdicts = _decide(names, RELEASE_FFB3E2D)
    assert pick is None
    goal, trajectory = verdicts["goal rule (session 14)"], verdicts["trajectory rule (session 10)"]
    # The goal rule: every candidate's top mode is worse on the mean of the two scored rows.
    for name in names:
        assert "mean scored minFDE1 ratio below 1" in _failed(goal[name][0]), name
    # r25 passes the trajectory rule's mean, but its Lankershim scored top mode is 3.0 % worse (limit 1 %).
    clauses, mean = trajectory["r25"]
    assert abs(mean - 0.9946) < 5e-5
    assert "minFDE1 on lankershim-scored and us101-scored at most 1% worse" in _failed(clauses)


def test_session_25_turn_repeat_candidates_all_fail_and_the_release_stands():
    names = ("r27", "r28", "r27_r28_average")
    pick, verdicts = _decide(names, RELEASE_FFB3E2D)
    assert pick is None
    trajectory = verdicts["trajectory rule (session 10)"]
    # Each loses 1.3 % or more on a scored best of six (limit 1 %), whatever the turns gain.
    for name, expected_mean in (("r27", 1.0103), ("r28", 1.0243), ("r27_r28_average", 1.0132)):
        clauses, mean = trajectory[name]
        assert abs(mean - expected_mean) < 5e-5, name
        assert "minFDE6 on lankershim-scored and us101-scored at most 1% worse" in _failed(clauses), name
    # r28's freeway scored top mode is no longer below constant velocity's (2.376 against 2.353).
    assert "minFDE1 below cv on all four real rows" in _failed(verdicts["goal rule (session 14)"]["r28"][0])


def test_session_26_deadzone_candidates_all_fail_and_the_release_stands():
    names = ("r29", "r30", "r29_r30_average")
    pick, verdicts = _decide(names, RELEASE_FFB3E2D)
    assert pick is None
    goal = verdicts["goal rule (session 14)"]
    # r29 fails the goal rule on one clause only: the freeway's 18 focal agents, best of six 6.1 % worse (limit 5 %).
    clauses, mean = goal["r29"]
    assert _failed(clauses) == ["minFDE6 on lankershim-focal and us101-focal at most 5% worse"]
    assert abs(mean - 0.9947) < 5e-5
    # r30 and the average lose the SUMO top-1 hit goal that the release meets.
    for name in ("r30", "r29_r30_average"):
        assert "keeps every goal the release meets" in _failed(goal[name][0]), name


def test_session_27_the_stay_mode_on_the_release_ships():
    """The release's weights with --stay-mode, not retrained, pass both rules; r31 (turn repeat and deadzone) fails."""
    pick, verdicts = _decide(("release_stay", "r31"), RELEASE_FFB3E2D)
    assert pick == "release_stay"
    for rule, expected_mean in (("goal rule (session 14)", 0.9930), ("trajectory rule (session 10)", 0.9876)):
        clauses, mean = verdicts[rule]["release_stay"]
        assert not _failed(clauses) and abs(mean - expected_mean) < 5e-5, rule
    # r31 loses 2.5 % on the freeway's scored best of six (limit 1 %) and the SUMO top-1 hit goal.
    failed = _failed(verdicts["goal rule (session 14)"]["r31"][0])
    assert {"minFDE6 on lankershim-scored and us101-scored at most 1% worse", "keeps every goal the release meets"} <= set(failed)
    # What shipped is that candidate, measured again under the shipped checkpoint's path.
    _assert_same_results(RELEASE_STAY, "accuracy_candidate_release_stay.json")


def test_session_27_turn_repeat_with_deadzone_candidates_all_fail_against_either_release():
    names = ("r31", "r32", "r31_r32_average")
    for release, expected in ((RELEASE_FFB3E2D, (1.0175, 1.0179, 1.0166)), (RELEASE_STAY, (1.0304, 1.0306, 1.0294))):
        pick, verdicts = _decide(names, release)
        assert pick is None, release
        for name, expected_mean in zip(names, expected):
            clauses, mean = verdicts["trajectory rule (session 10)"][name]
            assert abs(mean - expected_mean) < 5e-5, (release, name)
            # Each loses 2.5 % or more on the freeway's scored best of six (limit 1 %) and the SUMO top-1 hit goal.
            failed = _failed(clauses)
            assert "minFDE6 on lankershim-scored and us101-scored at most 1% worse" in failed, (release, name)
            assert "keeps every goal the release meets" in failed, (release, name)


def test_session_28_only_the_interpolation_with_the_turn_repeat_passes_a_rule():
    """r33/r34 (the stay mode trained in), their average, both interpolations with the release (WiSE-FT, a = 0.5), the
    release's weights with lane-following turn modes, not retrained, and r35 (trained with them), against the release
    of session 27."""
    names = ("r33", "r34", "r33_r34_average", "release_r33_r34_wise", "release_r27_r28_wise", "release_lane_nearest",
             "release_lane", "r35")
    pick, verdicts = _decide(names, RELEASE_STAY)
    assert pick == "release_r27_r28_wise"
    goal, trajectory = verdicts["goal rule (session 14)"], verdicts["trajectory rule (session 10)"]
    # It passes the goal rule by a hair (scored top mode 0.9999 x the release's); no other candidate passes either rule.
    clauses, mean = goal["release_r27_r28_wise"]
    assert not _failed(clauses) and abs(mean - 0.9999) < 5e-5
    assert [name for name in names if not _failed(goal[name][0])] == ["release_r27_r28_wise"]
    assert all(_failed(trajectory[name][0]) for name in names)
    for name, expected_mean in zip(names, (1.0102, 1.0166, 1.0112, 1.0037, 1.0040, 0.8942, 0.8953, 0.8464)):
        assert abs(trajectory[name][1] - expected_mean) < 5e-5, name
    # Lane-following turn modes (both versions: the nearest lane point, and the continuous weights that r35 trains with):
    # best of six 5 % (Lankershim) and 15 % (US-101) better on the scored agents, but the ranking, never trained with
    # them, loses the top-1 hit goal on the freeway's focal agents and on SUMO.
    release = release_rule.model_rows(_report(RELEASE_STAY))
    for name in ("release_lane_nearest", "release_lane"):
        clauses, _ = goal[name]
        assert _failed(clauses) == ["mean scored minFDE1 ratio below 1", "keeps every goal the release meets"], name
        assert "us101-focal top1-hit >= 0.35" in clauses[-1].detail and "sumo top1-hit >= 0.35" in clauses[-1].detail
        lane = release_rule.model_rows(_report(f"accuracy_candidate_{name}.json"))
        for row, better_than in (("lankershim-scored", 0.95), ("us101-scored", 0.85)):
            assert lane[row]["model"]["minFDE6"] < better_than * release[row]["model"]["minFDE6"], (name, row)
    # r35: best of six 9.5 % and 21 % better on the scored agents, but its top mode loses to constant velocity on the
    # freeway (focal and scored) and more than 3 % to the release there: the ranking has not learnt the new modes.
    clauses, _ = goal["r35"]
    assert "minFDE1 below cv on all four real rows" in _failed(clauses)
    assert "us101-focal minFDE1 < cv" in clauses[-1].detail
    trained = release_rule.model_rows(_report("accuracy_candidate_r35.json"))
    for row, better_than in (("lankershim-scored", 0.91), ("us101-scored", 0.8)):
        assert trained[row]["model"]["minFDE6"] < better_than * release[row]["model"]["minFDE6"], row
    assert trained["us101-scored"]["model"]["minFDE1"] > trained["us101-scored"]["baseline:cv"]["minFDE1"]


def test_session_29_the_interpolation_with_the_turn_repeat_ships():
    """Session 28's pick shipped in session 29, measured again under the shipped checkpoint's path."""
    _assert_same_results(RELEASE_WISE, "accuracy_candidate_release_r27_r28_wise.json")


def test_session_29_lane_changes_r37_fails_on_its_top_mode():
    """r37 (r35's command with --lane-changes, from this release): every best of six better, every scored top mode worse."""
    goal, trajectory = _rejected("r37")
    assert abs(goal[1] - 1.0354) < 5e-5 and abs(trajectory[1] - 0.9466) < 5e-5
    assert "minFDE1 below cv on all four real rows" in _failed(goal[0])
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]
    assert "us101-focal top1-hit >= 0.35" in trajectory[0][-1].detail and "sumo top1-hit >= 0.35" in trajectory[0][-1].detail


def test_the_release_against_itself_passes_neither_rule():
    release = release_rule.model_rows(_report(RELEASE_7860D2D))
    # Its US-101 top-1 is above cv's, and a ratio of exactly 1 is not an improvement.
    assert "minFDE1 below cv on all four real rows" in _failed(goal_rule(release, release)[0])
    assert _failed(trajectory_rule(release, release)[0]) == ["mean scored minFDE6 ratio below 1"]


def test_a_uniformly_better_candidate_ships_and_the_best_of_two_is_picked():
    release = _report(RELEASE_7860D2D)
    better, best = _scaled(release, 0.95), _scaled(release, 0.9)
    pick, verdicts = decide({"better": better, "best": best}, release)
    assert pick == "best"
    clauses, mean = verdicts["goal rule (session 14)"]["better"]
    assert not _failed(clauses) and abs(mean - 0.95) < 1e-9


def test_a_candidate_that_loses_a_goal_the_release_meets_fails():
    release = _report(RELEASE_7860D2D)
    candidate = _scaled(release, 0.9)
    candidate["sets"][release_rule.SUMO_ROW]["results"]["macformer:macformer-s-av1.pt"]["top1-hit"] = 0.30
    pick, verdicts = decide({"candidate": candidate}, release)
    assert pick is None
    for per_candidate in verdicts.values():
        assert _failed(per_candidate["candidate"][0]) == ["keeps every goal the release meets"]
        assert "sumo top1-hit >= 0.35" in per_candidate["candidate"][0][-1].detail


def test_the_command_prints_each_clause_and_the_decision(capsys):
    release_rule.main([str(RESULTS / "accuracy_candidate_r17.json"), "--release", str(RESULTS / RELEASE_7860D2D)])
    out = capsys.readouterr().out
    assert "[ ] minFDE6 on lankershim-scored and us101-scored at most 1% worse: lankershim-scored -0.1%, us101-scored +1.4%" in out
    assert out.rstrip().endswith("none passes: the release stands")


def test_session_30_r35_with_its_ranking_retrained_alone_fails():
    """r35's head re-trained alone (seed 1): r35's best of six exactly, its top mode still above cv on the freeway."""
    _assert_same_best_of_six("accuracy_candidate_r35.json", "accuracy_candidate_r35_ranking_s1.json")
    goal, trajectory = _rejected("r35_ranking_s1")
    assert abs(goal[1] - 1.0652) < 5e-5 and abs(trajectory[1] - 0.8432) < 5e-5
    assert "minFDE1 below cv on all four real rows" in _failed(goal[0])
    lost = trajectory[0][-1].detail
    assert all(f"{row} top1-hit >= 0.35" in lost for row in ("lankershim-focal", "us101-focal", "sumo"))


def test_session_31_release_with_junction_turns_fails_on_its_ranking_only():
    """The release's weights with --lane-turns --junction-turns: SUMO val's best of six meets issue 14's goal (the first
    model to), every best of six is better, and the untrained ranking loses the hit goals and Lankershim's top mode."""
    goal, trajectory = _rejected("release_junction")
    assert abs(goal[1] - 1.0265) < 5e-5 and abs(trajectory[1] - 0.9177) < 5e-5
    assert _failed(goal[0]) == ["mean scored minFDE1 ratio below 1", "minFDE1 on lankershim-scored and us101-scored at most 3% worse",
                                "keeps every goal the release meets"]
    assert "lost: lankershim-focal top1-hit >= 0.35; sumo top1-hit >= 0.35" == goal[0][-1].detail
    goals = release_rule.issue_goals(release_rule.model_rows(_report("accuracy_candidate_release_junction.json")))
    assert goals["sumo minFDE6 <= 0.8 x lane"] and not release_rule.issue_goals(release_rule.model_rows(_report(RELEASE_WISE)))[
        "sumo minFDE6 <= 0.8 x lane"]


def test_session_32_release_with_junction_turns_and_its_ranking_retrained_alone_fails():
    """Its head re-trained alone, seeds 1 and 2 and their average: the best of six stays exactly release + junction
    turns', the top mode moves by little, and the Lankershim focal and SUMO hit goals stay lost."""
    names = ("rj_ranking_s1", "rj_ranking_s2", "rj_ranking_avg")
    for name in names:
        _assert_same_best_of_six("accuracy_candidate_release_junction.json", f"accuracy_candidate_{name}.json")
    pick, verdicts = _decide(names, RELEASE_WISE)
    assert pick is None
    goal, trajectory = verdicts["goal rule (session 14)"], verdicts["trajectory rule (session 10)"]
    assert {name: round(goal[name][1], 4) for name in names} == {"rj_ranking_s1": 1.0201, "rj_ranking_s2": 1.0293,
                                                                   "rj_ranking_avg": 1.0169}
    lost = {name: goal[name][0][-1].detail for name in names}
    assert lost["rj_ranking_avg"] == "lost: sumo top1-hit >= 0.35"  # the average keeps Lankershim focal's (13 of 36)
    assert lost["rj_ranking_s1"] == lost["rj_ranking_s2"] == "lost: lankershim-focal top1-hit >= 0.35; sumo top1-hit >= 0.35"
    for name in names:
        assert "mean scored minFDE1 ratio below 1" in _failed(goal[name][0])
        assert abs(trajectory[name][1] - 0.9177) < 5e-5  # the trajectories' mean minFDE6 ratio, release + junction turns'


def test_session_32_r39_fails_on_lankershim_top_mode_and_the_hit_goals():
    """r39 (r35's command with --junction-turns): the best freeway top mode on the card, every best of six below the
    release's, and Lankershim's top mode 6.1 % worse with two hit goals lost."""
    goal, trajectory = _rejected("r39")
    assert abs(goal[1] - 1.0181) < 5e-5 and abs(trajectory[1] - 0.9168) < 5e-5
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]
    assert goal[0][-1].detail == "lost: lankershim-focal top1-hit >= 0.35; sumo top1-hit >= 0.35"
    r39, release = release_rule.model_rows(_report("accuracy_candidate_r39.json")), release_rule.model_rows(_report(RELEASE_WISE))
    assert all(r39[row]["model"]["minFDE6"] < release[row]["model"]["minFDE6"] for row in r39)
    assert r39["us101-scored"]["model"]["minFDE1"] < release["us101-scored"]["model"]["minFDE1"]


def test_session_32_the_mode_comparison_ranking_fails_like_the_head_without_it():
    """release + junction turns with --mode-comparison, the ranking trained alone (seed 1): the same best of six, SUMO's
    top mode better than without the comparison, and the same clauses failed."""
    _assert_same_best_of_six("accuracy_candidate_rj_ranking_s1.json", "accuracy_candidate_rjc_ranking_s1.json")
    without = release_rule.model_rows(_report("accuracy_candidate_rj_ranking_s1.json"))
    compared = release_rule.model_rows(_report("accuracy_candidate_rjc_ranking_s1.json"))
    assert compared["sumo"]["model"]["minFDE1"] < without["sumo"]["model"]["minFDE1"]
    goal, _ = _rejected("rjc_ranking_s1")
    assert abs(goal[1] - 1.0228) < 5e-5
    assert _failed(goal[0]) == ["mean scored minFDE1 ratio below 1", "minFDE1 on lankershim-scored and us101-scored at most 3% worse",
                                "keeps every goal the release meets"]
    assert goal[0][-1].detail == "lost: lankershim-focal top1-hit >= 0.35; sumo top1-hit >= 0.35"


def test_session_34_the_keep_mode_on_its_turn_lanes_fails_on_the_hit_goals():
    """release + junction turns + keep turn lanes (not retrained): the turning agents' top mode takes back most of what
    junction turns lost, the freeway rows are exactly junction turns', SUMO's best-of-six goal is met, and the
    Lankershim focal and SUMO hit goals stay lost."""
    # No junction lanes on US-101's map: its rows are release + junction turns' exactly.
    _assert_same_results("accuracy_candidate_release_junction.json", "accuracy_candidate_release_junction_keep.json",
                         rows=("us101-focal", "us101-scored"))
    junction = release_rule.model_rows(_report("accuracy_candidate_release_junction.json"))
    keep = release_rule.model_rows(_report("accuracy_candidate_release_junction_keep.json"))
    assert keep["lankershim-scored"]["model"]["minFDE1"] < junction["lankershim-scored"]["model"]["minFDE1"]
    goal, trajectory = _rejected("release_junction_keep")
    assert abs(goal[1] - 1.0082) < 5e-5 and abs(trajectory[1] - 0.9147) < 5e-5
    assert _failed(goal[0]) == ["mean scored minFDE1 ratio below 1", "keeps every goal the release meets"]
    assert goal[0][-1].detail == "lost: lankershim-focal top1-hit >= 0.35; sumo top1-hit >= 0.35"
    assert release_rule.issue_goals(keep)["sumo minFDE6 <= 0.8 x lane"]
    assert not release_rule.issue_goals(release_rule.model_rows(_report(RELEASE_WISE)))["sumo minFDE6 <= 0.8 x lane"]


def test_session_34_the_keep_modes_ranking_retrained_fails_only_on_the_hit_goals():
    """Its ranking re-trained with the comparison (seed 1, rjc-ranking seed 1's batches): the same best of six, every
    minFDE1 and minFDE6 clause of the trajectory rule passed, the Lankershim focal and SUMO hit goals still lost."""
    _assert_same_best_of_six("accuracy_candidate_release_junction_keep.json", "accuracy_candidate_rjkc_ranking_s1.json")
    retrained = release_rule.model_rows(_report("accuracy_candidate_rjkc_ranking_s1.json"))
    straight_on = release_rule.model_rows(_report("accuracy_candidate_rjc_ranking_s1.json"))
    assert retrained["lankershim-scored"]["model"]["minFDE1"] < straight_on["lankershim-scored"]["model"]["minFDE1"]
    goal, trajectory = _rejected("rjkc_ranking_s1")
    assert abs(goal[1] - 1.0074) < 5e-5 and abs(trajectory[1] - 0.9147) < 5e-5
    assert _failed(trajectory[0]) == ["keeps every goal the release meets"]
    assert trajectory[0][-1].detail == "lost: lankershim-focal top1-hit >= 0.35; sumo top1-hit >= 0.35"


def test_session_34_r41_fails_on_lankershim_top_mode_and_the_sumo_hit_goal():
    """r41 (r39's command with --keep-turn-lanes): the turning agents' top mode better than r39's, Lankershim focal's
    hit goal kept, Lankershim scored's top mode 4.7 % worse than the release's and SUMO's hit goal lost."""
    goal, trajectory = _rejected("r41")
    assert abs(goal[1] - 1.0265) < 5e-5 and abs(trajectory[1] - 0.9220) < 5e-5
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]
    assert goal[0][-1].detail == "lost: sumo top1-hit >= 0.35"
    r41, r39 = (_report(f"accuracy_candidate_{name}.json") for name in ("r41", "r39"))
    turning = "moving, turns (> 30 deg by the horizon)"
    lankershim = release_rule.REAL_ROWS["lankershim-scored"]
    assert (r41["sets"][lankershim]["by_motion"][turning]["macformer:r41.pt"]["minFDE1"]
            < r39["sets"][lankershim]["by_motion"][turning]["macformer:r39.pt"]["minFDE1"])


def test_session_35_distinct_turn_modes_on_the_release_fail_on_the_hit_goals():
    """Release + distinct turn modes (not retrained): the turning agents' best of six better than with the keep mode's
    turn lanes alone, nothing changed where no target turns (US-101), the hit goals still lost."""
    keep, distinct = (release_rule.model_rows(_report(f"accuracy_candidate_{name}.json"))
                      for name in ("release_junction_keep", "release_junction_distinct"))
    for row in ("lankershim-scored", "sumo"):
        assert distinct[row]["model"]["minFDE6"] < keep[row]["model"]["minFDE6"]
    _assert_same_results("accuracy_candidate_release_junction_keep.json", "accuracy_candidate_release_junction_distinct.json",
                         rows=("us101-scored", "us101-focal"))
    goal, trajectory = _rejected("release_junction_distinct")
    assert abs(goal[1] - 1.0075) < 5e-5 and abs(trajectory[1] - 0.9120) < 5e-5
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]
    assert goal[0][-1].detail == "lost: lankershim-focal top1-hit >= 0.35; sumo top1-hit >= 0.35"


def test_session_35_the_keep_modes_ranking_seed_2_and_the_average_fail():
    """rjkc-ranking seed 2 (seed 1's command and start) and the average of the two: the best of six frozen, seed 2's
    top mode worse than constant velocity on US-101 scored, both fail both rules on Lankershim scored's minFDE1 and the
    hit goals."""
    for name in ("rjkc_ranking_s2", "rjkc_ranking_avg"):
        _assert_same_best_of_six("accuracy_candidate_rjkc_ranking_s1.json", f"accuracy_candidate_{name}.json")
    seed_2_goal, _ = _rejected("rjkc_ranking_s2")
    assert abs(seed_2_goal[1] - 1.0386) < 5e-5 and "minFDE1 below cv on all four real rows" in _failed(seed_2_goal[0])
    goal, trajectory = _rejected("rjkc_ranking_avg")
    assert abs(goal[1] - 1.0137) < 5e-5 and abs(trajectory[1] - 0.9147) < 5e-5
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]
    assert trajectory[0][-1].detail == "lost: lankershim-focal top1-hit >= 0.35; sumo top1-hit >= 0.35"


def test_session_35_distinct_turn_modes_with_the_ranking_retrained_fail_on_the_top_mode_and_the_hit_goals():
    """rjdc-ranking seeds 1 and 2 and their average: the best of six of release + distinct turn modes, SUMO's top mode
    better than the release's for both seeds, and every one fails both rules on Lankershim scored's top mode and the
    hit goals."""
    release = release_rule.model_rows(_report(RELEASE_WISE))
    for name in ("rjdc_ranking_s1", "rjdc_ranking_s2", "rjdc_ranking_avg"):
        _assert_same_best_of_six("accuracy_candidate_release_junction_distinct.json", f"accuracy_candidate_{name}.json")
        goal, trajectory = _rejected(name)
        assert abs(trajectory[1] - 0.9120) < 5e-5 and goal[1] > 1.01
        assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                          "keeps every goal the release meets"]
        assert "lankershim-focal top1-hit >= 0.35; " in trajectory[0][-1].detail
        assert trajectory[0][-1].detail.endswith("sumo top1-hit >= 0.35")
    for name in ("rjdc_ranking_s1", "rjdc_ranking_s2"):
        retrained = release_rule.model_rows(_report(f"accuracy_candidate_{name}.json"))
        assert retrained["sumo"]["model"]["minFDE1"] < release["sumo"]["model"]["minFDE1"]


def test_session_35_the_ranking_continued_for_as_many_steps_again_fails_on_two_hit_goals_only():
    """rjdc-ranking seed 1 continued (660 steps): the same best of six, every top mode better than after 330 steps,
    every minFDE clause of the trajectory rule passed; the Lankershim focal and SUMO hit goals lost (11 of 36, 69 of
    200)."""
    _assert_same_best_of_six("accuracy_candidate_rjdc_ranking_s1.json", "accuracy_candidate_rjdc_ranking_s1_long.json")
    short, long = (release_rule.model_rows(_report(f"accuracy_candidate_{name}.json"))
                   for name in ("rjdc_ranking_s1", "rjdc_ranking_s1_long"))
    for row in short:
        assert long[row]["model"]["minFDE1"] < short[row]["model"]["minFDE1"], row
    goal, trajectory = _rejected("rjdc_ranking_s1_long")
    assert abs(goal[1] - 1.0015) < 5e-5 and abs(trajectory[1] - 0.9120) < 5e-5
    assert _failed(trajectory[0]) == ["keeps every goal the release meets"]
    assert trajectory[0][-1].detail == "lost: lankershim-focal top1-hit >= 0.35; sumo top1-hit >= 0.35"
    assert round(long["sumo"]["model"]["top1-hit"] * 200) == 69


def test_session_35_the_ranking_continued_twice_fails_only_on_lankershim_focal_hit_goal_in_the_goal_rule():
    """rjdc-ranking seed 1 continued twice (990 steps): SUMO's hit goal met again (72 of 200), the mean scored minFDE1
    ratio below 1; the goal rule fails on Lankershim focal's hit goal alone, the trajectory rule also on Lankershim
    scored's top mode."""
    _assert_same_best_of_six("accuracy_candidate_rjdc_ranking_s1.json", "accuracy_candidate_rjdc_ranking_s1_long2.json")
    goal, trajectory = _rejected("rjdc_ranking_s1_long2")
    assert abs(goal[1] - 0.9954) < 5e-5 and abs(trajectory[1] - 0.9120) < 5e-5
    assert _failed(goal[0]) == ["keeps every goal the release meets"]
    assert goal[0][-1].detail == "lost: lankershim-focal top1-hit >= 0.35"
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]


def test_session_36_junction_keep_on_the_release_keeps_the_freeway_and_fails_on_lankershims_top_mode_and_sumos_hit_goal():
    """Release + junction keep, with and without the distinct turn modes (not retrained): every US-101 figure the
    release's (no junction on its map), Lankershim focal's hit goal back with the distinct turn modes (15 of 36); both
    fail both rules on Lankershim scored's minFDE1 and SUMO's hit goal."""
    for name in ("release_keep_at_junctions", "release_keep_at_junctions_distinct"):
        _assert_same_results(RELEASE_WISE, f"accuracy_candidate_{name}.json", rows=("us101-scored", "us101-focal"), rel=1e-6)
    goal, trajectory = _rejected("release_keep_at_junctions")
    assert abs(goal[1] - 1.0259) < 5e-5
    goal, trajectory = _rejected("release_keep_at_junctions_distinct")
    assert abs(goal[1] - 1.0094) < 5e-5 and abs(trajectory[1] - 0.9830) < 5e-5
    for clauses in (goal[0], trajectory[0]):
        assert clauses[-1].detail == "lost: sumo top1-hit >= 0.35"
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]
    rows = release_rule.model_rows(_report("accuracy_candidate_release_keep_at_junctions_distinct.json"))
    assert round(rows["lankershim-focal"]["model"]["top1-hit"] * 36) == 15


def test_session_36_the_junction_keep_ranking_retrained_fails_and_ranks_the_freeway_worse_than_the_release():
    """rjkd-ranking seed 1: the best of six of release + junction keep + distinct turn modes, US-101's anchors the
    release's, yet the re-trained head's US-101 scored top mode is worse than constant velocity; fails both rules."""
    _assert_same_best_of_six("accuracy_candidate_release_keep_at_junctions_distinct.json",
                             "accuracy_candidate_rjkd_ranking_s1.json")
    goal, trajectory = _rejected("rjkd_ranking_s1")
    assert abs(goal[1] - 1.0177) < 5e-5 and abs(trajectory[1] - 0.9830) < 5e-5
    assert "minFDE1 below cv on all four real rows" in _failed(goal[0])
    assert goal[0][0].detail.endswith("us101-scored 2.366/2.353")
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]


def test_session_37_the_junction_keep_ranking_trained_three_times_as_long_fails_on_sumos_hit_goal():
    """rjkd-ranking seed 1 continued twice (990 steps): the same best of six, the freeway's top mode back below constant
    velocity and the release's (2.327), Lankershim focal's hit goal held (13 of 36); fails both rules on SUMO's hit
    goal (60 of 200) and the goal rule's mean, the trajectory rule also on Lankershim scored's top mode (+2.3 %)."""
    _assert_same_best_of_six("accuracy_candidate_rjkd_ranking_s1.json", "accuracy_candidate_rjkd_ranking_s1_long2.json")
    rows = release_rule.model_rows(_report("accuracy_candidate_rjkd_ranking_s1_long2.json"))
    release = release_rule.model_rows(_report(RELEASE_WISE))
    assert rows["us101-scored"]["model"]["minFDE1"] < release["us101-scored"]["model"]["minFDE1"]
    assert round(rows["lankershim-focal"]["model"]["top1-hit"] * 36) == 13
    assert round(rows["sumo"]["model"]["top1-hit"] * 200) == 60
    goal, trajectory = _rejected("rjkd_ranking_s1_long2")
    assert abs(goal[1] - 1.0103) < 5e-5 and abs(trajectory[1] - 0.9830) < 5e-5
    assert _failed(goal[0]) == ["mean scored minFDE1 ratio below 1", "keeps every goal the release meets"]
    for clauses in (goal[0], trajectory[0]):
        assert clauses[-1].detail == "lost: sumo top1-hit >= 0.35"
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]


def test_session_38_ten_passes_over_the_junction_keep_rankings_inputs_fail_on_the_top_modes_and_sumos_hit_goal():
    """rjkd-ranking seed 1 with ten passes over its 330 batches: the same best of six, Lankershim focal's hit goal back
    to this release's 16 of 36, but the top modes of the scored rows worse than after one pass (US-101 scored above
    constant velocity) and SUMO's hit goal lost (64 of 200)."""
    _assert_same_best_of_six("accuracy_candidate_rjkd_ranking_s1.json", "accuracy_candidate_rjkd_ranking_s1_p10.json")
    rows = release_rule.model_rows(_report("accuracy_candidate_rjkd_ranking_s1_p10.json"))
    assert round(rows["lankershim-focal"]["model"]["top1-hit"] * 36) == 16
    assert round(rows["sumo"]["model"]["top1-hit"] * 200) == 64
    goal, trajectory = _rejected("rjkd_ranking_s1_p10")
    assert abs(goal[1] - 1.0442) < 5e-5 and abs(trajectory[1] - 0.9830) < 5e-5
    assert _failed(goal[0]) == ["minFDE1 below cv on all four real rows", "mean scored minFDE1 ratio below 1",
                                "minFDE1 on lankershim-scored and us101-scored at most 3% worse",
                                "keeps every goal the release meets"]
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]


def test_session_38_rjdc_after_ten_passes_fails_the_goal_rule_only_on_its_mean_and_its_average_with_its_start_passes():
    """rjdc-ranking seed 1 after 990 steps and ten passes over 330 more batches keeps every goal (Lankershim focal 13 of
    36, SUMO 71 of 200) and fails the goal rule only on the mean scored minFDE1 ratio (1.0025); the average of its head
    with the one before the passes passes the goal rule (0.9991). Both fail the trajectory rule on Lankershim scored's
    top mode. The average ships only once seed 2's path passes too (MODEL_CARD.md)."""
    for name in ("rjdc_ranking_s1_long2_p10", "rjdc_ranking_s1_long2_p10_average"):
        _assert_same_best_of_six("accuracy_candidate_rjdc_ranking_s1_long2.json", f"accuracy_candidate_{name}.json")
    goal, trajectory = _rejected("rjdc_ranking_s1_long2_p10")
    assert abs(goal[1] - 1.0025) < 5e-5 and _failed(goal[0]) == ["mean scored minFDE1 ratio below 1"]
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse"]
    pick, verdicts = _decide(("rjdc_ranking_s1_long2_p10_average",), RELEASE_WISE)
    assert pick == "rjdc_ranking_s1_long2_p10_average"
    goal, trajectory = (verdicts[rule]["rjdc_ranking_s1_long2_p10_average"]
                        for rule in ("goal rule (session 14)", "trajectory rule (session 10)"))
    assert abs(goal[1] - 0.9991) < 5e-5 and not _failed(goal[0])
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse"]


def test_session_39_seed_2s_path_fails_so_seed_1s_average_does_not_ship():
    """The same path on seed 2 (continued with seeds 5 and 6, ten passes with seed 7, the average of the heads before
    and after the passes): the same best of six as seed 1's, but Lankershim scored's top mode +4.8 % and Lankershim
    focal's hit goal lost (12 of 36), so it fails both rules and, as fixed before, seed 1's average does not ship."""
    _assert_same_best_of_six("accuracy_candidate_rjdc_ranking_s1_long2_p10_average.json",
                             "accuracy_candidate_rjdc_ranking_s2_long2_p10_average.json")
    rows = release_rule.model_rows(_report("accuracy_candidate_rjdc_ranking_s2_long2_p10_average.json"))
    assert round(rows["lankershim-focal"]["model"]["top1-hit"] * 36) == 12
    goal, trajectory = _rejected("rjdc_ranking_s2_long2_p10_average")
    assert abs(goal[1] - 1.0061) < 5e-5
    assert _failed(goal[0]) == ["mean scored minFDE1 ratio below 1",
                                "minFDE1 on lankershim-scored and us101-scored at most 3% worse",
                                "keeps every goal the release meets"]
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]


def test_session_39_the_average_of_both_seeds_heads_fails_on_its_mean_and_lankershims_top_mode():
    """The weight average of the four heads of both seeds' averages: the best of six unchanged, but worse than either
    seed on US-101 scored's top mode (its comparison layers start from unrelated seeds), so it fails both rules."""
    _assert_same_best_of_six("accuracy_candidate_rjdc_ranking_s1_long2_p10_average.json",
                             "accuracy_candidate_rjdc_ranking_seeds_average.json")
    seeds = [release_rule.model_rows(_report(f"accuracy_candidate_rjdc_ranking_{name}.json"))["us101-scored"]["model"]
             for name in ("s1_long2_p10_average", "s2_long2_p10_average", "seeds_average")]
    assert seeds[2]["minFDE1"] > max(seeds[0]["minFDE1"], seeds[1]["minFDE1"])
    goal, trajectory = _rejected("rjdc_ranking_seeds_average")
    assert abs(goal[1] - 1.0126) < 5e-5
    assert _failed(goal[0]) == ["mean scored minFDE1 ratio below 1",
                                "minFDE1 on lankershim-scored and us101-scored at most 3% worse"]
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse"]


def test_session_39_junction_bow_probe_moves_lankershims_ranking_by_less_than_the_seed_spread():
    """rjdc-ranking seed 1 with --junction-bow 1.75 against the same run without it (same seed, same batches): the best
    of six the same, Lankershim scored's top mode 0.5 % better (1.715 against 1.723), less than the two seeds' 3 %;
    it fails both rules, on the freeway focal top mode and three hit goals among others."""
    _assert_same_best_of_six("accuracy_candidate_rjdc_ranking_s1.json", "accuracy_candidate_rjdc_ranking_bow_s1.json")
    bow, plain = (release_rule.model_rows(_report(f"accuracy_candidate_rjdc_ranking_{name}.json"))["lankershim-scored"]
                  ["model"]["minFDE1"] for name in ("bow_s1", "s1"))
    assert 0.99 < bow / plain < 1.0
    goal, trajectory = _rejected("rjdc_ranking_bow_s1")
    assert abs(goal[1] - 1.0061) < 5e-5
    assert _failed(goal[0]) == ["minFDE1 below cv on all four real rows", "mean scored minFDE1 ratio below 1",
                                "keeps every goal the release meets"]
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]


def test_session_40_probability_ensembles_of_the_rjdc_heads_fail():
    """E2 (both seeds' averages) and E3 (with the release's own head on the rjdc anchors), their probabilities
    averaged: the best of six of the rjdc anchors, and neither passes. E2 ranks Lankershim scored no better than the
    weight average of the same heads (+3.9 %); E3 fails the goal rule only on its mean (1.0019) and SUMO's hit goal."""
    _assert_same_best_of_six("accuracy_candidate_rjdc_ranking_s1_long2_p10_average.json", "accuracy_candidate_rjdc_E2.json")
    _assert_same_best_of_six("accuracy_candidate_rjdc_ranking_s1_long2_p10_average.json", "accuracy_candidate_rjdc_E3.json")
    goal, trajectory = _rejected("rjdc_E2")
    assert abs(goal[1] - 1.0076) < 5e-5
    assert _failed(goal[0]) == ["mean scored minFDE1 ratio below 1",
                                "minFDE1 on lankershim-scored and us101-scored at most 3% worse"]
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse"]
    goal, trajectory = _rejected("rjdc_E3")
    assert abs(goal[1] - 1.0019) < 5e-5
    assert _failed(goal[0]) == ["mean scored minFDE1 ratio below 1", "keeps every goal the release meets"]
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]
    sumo = release_rule.model_rows(_report("accuracy_candidate_rjdc_E3.json"))["sumo"]["model"]
    assert round(sumo["top1-hit"] * 200) == 68


def test_session_40_the_junction_bow_replicates_on_lankershims_turning_agents_on_seed_2():
    """rjdc-ranking seed 2 with --junction-bow 1.75 against the same run without it: Lankershim scored's 64 turning
    agents' top mode falls by at least the pre-registered 0.17 m (it fell 0.34 m on seed 1), the best of six the same;
    as a 330-step head it fails both rules."""
    _assert_same_best_of_six("accuracy_candidate_rjdc_ranking_s2.json", "accuracy_candidate_rjdc_ranking_bow_s2.json")

    def turning(name: str) -> float:
        result = _report(f"accuracy_candidate_rjdc_ranking_{name}.json")["sets"]["NGSIM Lankershim val (real), scored agents"]
        group = result["by_motion"]["moving, turns (> 30 deg by the horizon)"]
        model = next(key for key in group if not key.startswith("baseline:"))
        assert group[model]["agents"] == 64
        return group[model]["minFDE1"]

    assert turning("s1") - turning("bow_s1") > 0.17 and turning("s2") - turning("bow_s2") > 0.17
    goal, trajectory = _rejected("rjdc_ranking_bow_s2")
    assert abs(goal[1] - 1.0261) < 5e-5
    assert "keeps every goal the release meets" in _failed(goal[0]) and "keeps every goal the release meets" in _failed(trajectory[0])


def test_session_41_the_ensemble_of_the_bowed_heads_trained_twice_as_long_fails_on_its_mean_alone():
    """Both seeds' bowed rjdc heads at 660 steps, their probabilities averaged: the best of six of the rjdc anchors;
    the goal rule fails on its mean alone (1.0046), every goal the release meets kept and SUMO's best-of-six goal met;
    the trajectory rule fails on Lankershim scored's top mode."""
    _assert_same_best_of_six("accuracy_candidate_rjdc_E2.json", "accuracy_candidate_rjdc_bow_long_E2.json")
    goal, trajectory = _rejected("rjdc_bow_long_E2")
    assert abs(goal[1] - 1.0046) < 5e-5
    assert _failed(goal[0]) == ["mean scored minFDE1 ratio below 1"]
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse"]
    rows = release_rule.model_rows(_report("accuracy_candidate_rjdc_bow_long_E2.json"))
    assert round(rows["sumo"]["model"]["top1-hit"] * 200) == 70
    assert release_rule.issue_goals(rows)["sumo minFDE6 <= 0.8 x lane"]


def test_session_41_the_third_round_of_the_bowed_heads_passes_the_mean_and_loses_two_hit_goals():
    """The same ensemble after 330 more steps of each head: the mean scored minFDE1 ratio below 1 (0.9941), Lankershim
    focal's and SUMO's top-1 hit goals lost by one agent each; the release stands."""
    _assert_same_best_of_six("accuracy_candidate_rjdc_bow_long_E2.json", "accuracy_candidate_rjdc_bow_long2_E2.json")
    goal, trajectory = _rejected("rjdc_bow_long2_E2")
    assert abs(goal[1] - 0.9941) < 5e-5
    assert _failed(goal[0]) == ["keeps every goal the release meets"]
    assert _failed(trajectory[0]) == ["minFDE1 on lankershim-scored and us101-scored at most 1% worse",
                                      "keeps every goal the release meets"]
    rows = release_rule.model_rows(_report("accuracy_candidate_rjdc_bow_long2_E2.json"))
    assert round(rows["lankershim-focal"]["model"]["top1-hit"] * 36) == 12
    assert round(rows["sumo"]["model"]["top1-hit"] * 200) == 69


@pytest.mark.parametrize("name, mean, sumo_hits", [("mixture_M660", 0.9998, 61), ("mixture_M990", 0.9963, 67),
                                                    ("mixture_M1320", 0.9961, 65)])
def test_session_42_the_mixtures_of_this_release_and_the_bowed_heads_lose_only_sumos_hit_goal(name, mean, sumo_hits):
    """This release's modes and the bowed lane-mode heads' pooled and reduced to six: the mean scored minFDE1 ratio
    below 1, every real row's best of six better than the release's and SUMO's best-of-six goal met; both rules fail
    on SUMO's top-1 hit goal alone (70 of 200 needed)."""
    goal, trajectory = _rejected(name)
    assert abs(goal[1] - mean) < 5e-5
    assert _failed(goal[0]) == _failed(trajectory[0]) == ["keeps every goal the release meets"]
    rows, release = (release_rule.model_rows(_report(f)) for f in (f"accuracy_candidate_{name}.json", RELEASE_WISE))
    assert round(rows["sumo"]["model"]["top1-hit"] * 200) == sumo_hits
    assert all(rows[key]["model"]["minFDE6"] < release[key]["model"]["minFDE6"] for key in rows if key != "sumo")
    assert release_rule.issue_goals(rows)["sumo minFDE6 <= 0.8 x lane"]



def test_session_43_both_seeds_of_the_pooled_ranking_pass_the_goal_rule_and_p2_ships():
    """M1320's 12 pooled modes re-weighted by a pooled ranking trained alone, seeds 11 and 12: both pass the goal rule
    (the card's condition), every goal these files measure is met, and the lower mean, P2, ships with its figures."""
    pick, verdicts = _decide(("pooled_P1", "pooled_P2"), RELEASE_WISE)
    assert pick == "pooled_P2"
    goal = verdicts["goal rule (session 14)"]
    assert not _failed(goal["pooled_P1"][0]) and not _failed(goal["pooled_P2"][0])
    assert abs(goal["pooled_P1"][1] - 0.9874) < 5e-5 and abs(goal["pooled_P2"][1] - 0.9830) < 5e-5
    for name, sumo_hits in (("pooled_P1", 75), ("pooled_P2", 70)):
        rows = release_rule.model_rows(_report(f"accuracy_candidate_{name}.json"))
        assert all(release_rule.issue_goals(rows).values()), name  # SUMO's best-of-six goal too, which v9 missed
        assert round(rows["sumo"]["model"]["top1-hit"] * 200) == sumo_hits
    _assert_same_results(RELEASE_POOLED, "accuracy_candidate_pooled_P2.json")  # the shipped checkpoint measured again
