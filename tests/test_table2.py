"""Table 2 as the paper means it: the joint outcome *both* (stable and leaves the human
grabbing portion free) per pick, the random / candidates / oracle rows, on hand-made tables
whose counts and intervals are worked out by hand below."""

from __future__ import annotations

import dataclasses
import inspect
import json
import math

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("ur_analytic_ik")

from cograsp.config import CheckConfig, build_config  # noqa: E402
from cograsp.errors import ConfigError  # noqa: E402
from cograsp.labelers import picks  # noqa: E402
from cograsp.labelers.check_stage import candidate_subset  # noqa: E402

NOISE = [0.005, 0.05]
DROP = picks.FAILURE_TYPES.index("drop")
HAND = picks.FAILURE_TYPES.index("hand contact")


def table(oid, stable, free, failure=None, noise=NOISE, yaw=None):
    """Hand-made (m, T) pick checks: every pick simulated; failure 0 where stable, else drop,
    unless given."""
    stable = np.asarray(stable, bool)
    free = np.asarray(free, bool)
    m, t = stable.shape
    if failure is None:
        failure = np.where(stable, 0, DROP)
    ones = np.ones((m, t), bool)
    return picks.PickResults(
        object_id=oid, reachable=ones, table_free=ones, hand_contact=np.asarray(failure) == HAND,
        region_clear=free.any(axis=1), region_free=free, simulated=ones, stable=stable,
        slip_mm=np.zeros((m, t)), displacement_mm=np.zeros((m, t)), lift_m=np.zeros((m, t)),
        failure=np.asarray(failure, np.int8), joints=np.zeros((m, t, 6)),
        object_yaw=np.linspace(0, 1, t) if yaw is None else np.asarray(yaw, float),
        object_offset=np.zeros((t, 2)), base_distance=np.full(t, 0.5), base_azimuth=np.zeros(t),
        hand_index=np.arange(t), poses=np.tile(np.eye(4), (m, 1, 1)), openings=np.full(m, 0.04),
        object_from_tool0=np.tile(np.eye(4), (m, 1, 1)), world_from_robot=np.tile(np.eye(4), (t, 1, 1)),
        base_from_tool0=np.tile(np.eye(4), (m, t, 1, 1)), params={"execution_noise": list(noise)})


def close(rate, successes, n, ci):
    assert (rate["successes"], rate["n"]) == (successes, n)
    assert math.isclose(rate["rate"], successes / n)
    assert all(math.isclose(a, b, abs_tol=2e-4) for a, b in zip(rate["ci95"], ci, strict=True)), rate["ci95"]


def test_both_is_counted_per_pick_with_wilson_intervals(tmp_path):
    # a (tools): 2 grasps x 3 trials, with execution noise (every pick its own simulation)
    #   stable  [1 1 0]   free [1 0 1]   failure [none none drop]          both [1 0 0]
    #           [1 0 1]        [1 1 1]           [hand  drop none]              [0 0 1]
    # (1, 0) is stable and free but touched the hand on the way: not a success.
    a = table("a", [[1, 1, 0], [1, 0, 1]], [[1, 0, 1], [1, 1, 1]], [[0, 0, DROP], [HAND, DROP, 0]])
    # b (household): 1 grasp x 3 trials, stable [1 1 1], free [1 1 0] -> both [1 1 0]
    b = table("b", [[1, 1, 1]], [[1, 1, 0]])
    assert a.both.tolist() == [[True, False, False], [False, False, True]]
    s = picks.summarise_picks({"a": a, "b": b}, {"a": "tools", "b": "household"})
    # Wilson 95%: centre (p + z^2/2n) / (1 + z^2/n), half z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n)
    close(s["objects"]["a"]["both"], 2, 6, (0.0968, 0.7000))
    close(s["objects"]["a"]["stable"], 4, 6, (0.3000, 0.9032))  # noise: one sample per pick
    close(s["objects"]["a"]["region_free"], 5, 6, (0.4365, 0.9699))
    close(s["categories"]["household"]["both"], 2, 3, (0.2077, 0.9385))
    close(s["overall"]["both"], 4, 9, (0.1888, 0.7333))
    assert s["overall"]["picks"] == 9 and s["overall"]["simulations"] == 9
    assert s["categories"]["sharp objects"]["both"]["n"] == 0
    # without noise a grasp's trials share one simulation: stability has one sample per grasp
    quiet = dataclasses.replace(b, params={"execution_noise": [0.0, 0.0]})
    sq = picks.summarise_picks({"b": quiet}, {"b": "household"})["overall"]
    assert sq["stable"]["n"] == 1 and sq["both"]["n"] == 3 and sq["without_noise"] == ["b"]

    md, js, _ = picks.table2({"cograsp": {"a": a, "b": b}, "robot-centric": {"a": a, "b": b}},
                             {"a": "tools", "b": "household"}, tmp_path,
                             unchecked={"c": "no grasp fits"}, objects=["a", "b", "c"])
    text = md.read_text()
    assert "Objects (3): a, b, c" in text and "Not checked: c (no grasp fits)" in text
    assert "both: stable and leaves it free (%)" in text
    assert "| CoGrasp | 77.8 [" in text  # overall leaves: 5 + 2 of 9 picks
    assert "| a (tools) | CoGrasp | 83.3 [43.6, 97.0] | 66.7 [30.0, 90.3] | 33.3 [9.7, 70.0] | 6 | 6 |" in text
    assert "candidate checks" in text  # no candidates given: the bound rows are missing, and said so
    data = json.loads(js.read_text())
    assert data["object_ids"] == ["a", "b", "c"]
    assert data["rows"]["overall"]["cograsp"]["both"]["successes"] == 4
    assert data["objects"]["b"]["robot-centric"]["both"]["n"] == 3


def test_random_candidates_and_oracle_rows(tmp_path):
    # a: K = 4 candidates x 2 trials, P = 2; both per row: [1 0], [0 0], [1 1], [0 1]
    both_a = [[1, 0], [0, 0], [1, 1], [0, 1]]
    cand_a = table("a", both_a, np.ones((4, 2)))
    # b: nobody passes: stable everywhere, the region never free
    cand_b = table("b", np.ones((4, 2)), np.zeros((4, 2)))
    sel = {"a": table("a", [[1, 1], [0, 0]], np.ones((2, 2))), "b": table("b", [[1, 0], [1, 1]], np.zeros((2, 2)))}
    rows, none_pass = picks.bound_rows({"a": cand_a, "b": cand_b}, {"a": 2, "b": 2})
    assert none_pass == ["b"]
    # random: the first P rows of the seeded order; oracle: the best P rates (1.0, then 0.5 of
    # rows 0 and 3 tied: the earlier), in row order
    assert rows["random"]["a"].both.tolist() == [[True, False], [False, False]]
    assert rows["oracle"]["a"].both.tolist() == [[True, False], [True, True]]
    assert rows["candidates"]["a"] is cand_a
    # held-out oracle: at trial 0 the other trial's rates are [0, 0, 1, 1] -> rows 2, 3, scored
    # at trial 0: [1, 0]; at trial 1 the rates are [1, 0, 1, 0] -> rows 0, 2, scored: [0, 1]
    held = rows["oracle-held-out"]["a"]
    assert held.both.tolist() == [[True, False], [False, True]]
    assert held.poses.shape == (2, 4, 4) and held.joints.shape == (2, 2, 6)
    assert held.both.mean() <= rows["oracle"]["a"].both.mean()

    cats = {"a": "tools", "b": "household"}
    md, js, summary = picks.table2({"cograsp": sel, "robot-centric": sel}, cats, tmp_path,
                                   candidates={"a": cand_a, "b": cand_b})
    overall = {m: summary[m]["overall"]["both"] for m in ("random", "candidates", "oracle", "oracle-held-out",
                                                          "cograsp")}
    close(overall["random"], 1, 8, (0.0224, 0.4709))
    close(overall["candidates"], 4, 16, (0.1018, 0.4950))  # the share of all checked candidates
    close(overall["oracle"], 3, 8, (0.1368, 0.6943))
    assert overall["oracle-held-out"]["successes"] == 2  # a: 2 of 4 (above); b: none passes
    assert overall["candidates"]["rate"] == np.mean([cand_a.both.mean(), cand_b.both.mean()])
    for name in ("random", "candidates", "cograsp"):
        assert overall["oracle"]["rate"] >= overall[name]["rate"], name
    for oid in cats:  # per object too: the oracle bounds every choice of P of the K
        o = summary["oracle"]["objects"][oid]["both"]["rate"]
        assert o >= summary["random"]["objects"][oid]["both"]["rate"]
        assert o >= summary["candidates"]["objects"][oid]["both"]["rate"]
    text = md.read_text()
    assert "No checked candidate passes both: b (4 candidates x 2 trials)" in text
    assert "| oracle (best P of K, chosen knowing the outcome; upper bound) | " in text
    assert "| random (P of the candidates) |" in text
    data = json.loads(js.read_text())
    assert data["methods"] == ["cograsp", "robot-centric", "random", "candidates", "oracle", "oracle-held-out"]
    assert data["no_passing_candidate"] == {"b": "4 candidates x 2 trials"}
    assert data["rows"]["overall"]["oracle"]["both"]["successes"] == 3


def test_region_ceiling_bounds_any_selection_from_all_candidates(tmp_path):
    # a: 5 candidates, 1 clear, P = 2 -> at most 1 of every 2 picks; b: P = 2, none clear -> 0;
    # c: P = 1 (one grasp selected), 3 clear -> 1; d: P = 0, skipped
    clear = {"a": np.array([0, 0, 1, 0, 0], bool), "b": np.zeros(4, bool), "c": np.array([1, 1, 1], bool),
             "d": np.zeros(0, bool)}
    c = picks.region_ceiling(clear, {"a": 2, "b": 2, "c": 1, "d": 0})
    assert {o: e["ceiling"] for o, e in c["objects"].items()} == {"a": 0.5, "b": 0.0, "c": 1.0}
    assert c["objects"]["a"] == {"candidates": 5, "clear": 1, "size": 2, "ceiling": 0.5}
    # pooled by picks, as Table 2: (1 + 0 + 1) of (2 + 2 + 1) grasps per trial
    assert math.isclose(c["overall"], 2 / 5) and c["none_clear"] == ["b"]
    with pytest.raises(ConfigError, match="no candidates' region_clear for e"):
        picks.region_ceiling(clear, {"e": 1})
    # every selection of P of the candidates stays under it, whatever its trials: here the
    # CoGrasp rows of a and b, with a's one clear grasp free in every trial
    sel = {"a": table("a", np.ones((2, 3)), [[1, 1, 1], [0, 0, 0]]), "b": table("b", np.ones((2, 3)), np.zeros((2, 3)))}
    md, js, summary = picks.table2({"cograsp": sel, "robot-centric": sel}, {"a": "tools", "b": "household"},
                                   tmp_path, clear={"a": clear["a"], "b": clear["b"]})
    assert summary["cograsp"]["overall"]["region_free"]["rate"] == 0.25
    data = json.loads(js.read_text())
    assert data["ceiling"]["overall"] == 0.25  # (1 + 0) of (2 + 2)
    assert data["ceiling"]["objects"]["b"]["clear"] == 0
    assert ("any selection of P of all the robot candidates (not only the K checked) leaves the portion free "
            "in at most **25.0 %** of the picks") in md.read_text()
    assert "1 of the 9 candidates keep 1 cm off the region; none does on b." in md.read_text()


def test_checks_under_different_trials_are_refused(tmp_path):
    a = table("a", [[1, 1]], [[1, 1]])
    moved = table("a", [[1, 1]], [[1, 1]], yaw=[0.0, 0.3])
    with pytest.raises(ConfigError, match="different trials"):
        picks.table2({"cograsp": {"a": a}, "robot-centric": {"a": moved}}, {"a": "tools"}, tmp_path)
    with pytest.raises(ConfigError, match="different trials"):
        picks.table2({"cograsp": {"a": a}, "robot-centric": {"a": a}}, {"a": "tools"}, tmp_path,
                     candidates={"a": moved})
    with pytest.raises(ConfigError, match="exceeds"):
        picks.bound_rows({"a": a}, {"a": 2})


def test_noiseless_checks_are_named_in_the_report(tmp_path):
    a = table("a", [[1, 1]], [[1, 1]], noise=[0.0, 0.0])
    md, _, _ = picks.table2({"cograsp": {"a": a}, "robot-centric": {"a": a}}, {"a": "tools"}, tmp_path,
                            candidates={"a": a})
    assert "Checked without execution noise: a." in md.read_text()


def test_execution_noise_is_on_by_default():
    assert CheckConfig().execution_noise == picks.DEFAULT_EXECUTION_NOISE == (0.002, 0.03)
    default = inspect.signature(picks.check_picks).parameters["execution_noise"].default
    assert default == picks.DEFAULT_EXECUTION_NOISE
    for preset in ("tiny", "default", "paper"):
        assert build_config(preset=preset).check.execution_noise == (0.002, 0.03)
    cfg = build_config(preset="tiny", sets=["check.execution_noise=0,0"])
    assert cfg.check.execution_noise == (0.0, 0.0)
    with pytest.raises(ConfigError, match="execution_noise"):
        build_config(sets=["check.execution_noise=0.01"])
    with pytest.raises(ConfigError, match="below select.top"):
        build_config(sets=["check.candidates=1", "select.top=3"])


def test_candidate_subset_is_seeded_and_takes_all_when_few():
    from cograsp.seeds import rng_for

    a = candidate_subset(24, 4, rng_for(0, "builtin/mug-0", "check-candidates/subset"))
    b = candidate_subset(24, 4, rng_for(0, "builtin/mug-0", "check-candidates/subset"))
    assert a.tolist() == b.tolist() and len(set(a.tolist())) == 4 and a.max() < 24
    few = candidate_subset(3, 8, np.random.default_rng(1))
    assert sorted(few.tolist()) == [0, 1, 2]


def _perturbed(cases, noise, rng):
    """The cases' grasps perturbed as check_picks perturbs a pick: a uniform shift per axis,
    then a rotation vector uniform per component, applied about the gripper base."""
    from scipy.spatial.transform import Rotation

    out = []
    for c in cases:
        pose = c.object_from_gripper.copy()
        shift = rng.uniform(-noise[0], noise[0], 3)
        turn = rng.uniform(-noise[1], noise[1], 3)
        pose[:3, :3] = Rotation.from_rotvec(turn).as_matrix() @ pose[:3, :3]
        pose[:3, 3] += shift
        out.append(dataclasses.replace(c, object_from_gripper=pose))
    return out


@pytest.mark.slow
def test_good_grasps_hold_under_the_default_execution_noise():
    """docs/picks.md, "Execution noise": the 120 good calibration grasps with and without the
    default noise on top (measured 117/120 without, 113/120 with it, 105/120 at 5 mm / 0.05 rad)."""
    from cograsp.datagen.gripper import load_gripper
    from cograsp.labelers import calibration as cal

    cases = cal.calibration_set(120, 0, np.random.default_rng(20261212), load_gripper("robotiq_2f85"))
    held = {}
    for noise in ((0.0, 0.0), picks.DEFAULT_EXECUTION_NOISE, (0.005, 0.05)):
        res = cal.run_calibration(_perturbed(cases, noise, np.random.default_rng(7)))
        held[noise] = int(res.stable.sum())
        print(f"execution noise {noise}: good held {held[noise]}/{len(cases)}, by kind "
              f"{ {k: int(res.stable[res.kinds == k].sum()) for k in sorted(set(res.kinds))} }")
    assert held[picks.DEFAULT_EXECUTION_NOISE] >= 0.9 * len(cases)
    assert held[(0.0, 0.0)] - held[picks.DEFAULT_EXECUTION_NOISE] <= 0.05 * len(cases)
