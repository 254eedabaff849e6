"""Selection (scoring, aggregation, top-P, refinement) and the Table-1 evaluation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

from cograsp.errors import ConfigError, DataError
from cograsp.training.evaluate import (
    METHOD_NAMES,
    METHODS,
    PAPER_TABLE1,
    EvalObject,
    evaluate_table1,
    oracle_order,
    write_table1,
)
from cograsp.training.pointnet import NetSettings, PruningNet
from cograsp.training.select import (
    aggregate_scores,
    axis_angle_matrix,
    refine,
    score_pairs,
    select_grasps,
)

TINY = NetSettings(sa1_centres=32, sa1_k=8, sa1_radius=0.4, sa1_mlp=(16, 32), sa2_centres=8,
                   sa2_k=8, sa2_radius=0.8, sa2_mlp=(32, 64), global_mlp=(64,), head=(32,))  # fmt: skip


class CentroidDistance(nn.Module):
    """A known scorer: logit = 50 * (|centroid(g) - centroid(h)| - 0.08), metres."""

    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(50.0))

    def forward(self, g, h, c):
        return self.scale * ((g.mean(1) - h.mean(1)).norm(dim=-1) - 0.08)


def _scene(seed: int, M: int = 10, N: int = 4, pg: int = 32, ph: int = 32, pc: int = 64):
    rng = np.random.default_rng(seed)
    obj = rng.normal(size=(pc, 3)) * 0.03
    dirs_g = rng.normal(size=(M, 3))
    dirs_g /= np.linalg.norm(dirs_g, axis=1, keepdims=True)
    dirs_h = rng.normal(size=(N, 3))
    dirs_h /= np.linalg.norm(dirs_h, axis=1, keepdims=True)
    G = rng.normal(size=(M, pg, 3)) * 0.01 + 0.06 * dirs_g[:, None]
    H = rng.normal(size=(N, ph, 3)) * 0.01 + 0.06 * dirs_h[:, None]
    return obj.astype(np.float32), G.astype(np.float32), H.astype(np.float32), -dirs_g, -dirs_h


def test_scoring_path_equals_the_raw_forward_pass():
    net = PruningNet(TINY, generator=torch.Generator().manual_seed(0)).eval()
    obj, G, H, _, _ = _scene(0, M=5, N=3)
    ps = score_pairs(net, obj, G, H, batch=4)  # batches that cut across candidates
    with torch.no_grad():
        raw = torch.sigmoid(net(torch.as_tensor(G).repeat_interleave(3, 0),
                                torch.as_tensor(H).repeat(5, 1, 1),
                                torch.as_tensor(obj)[None].expand(15, -1, -1))).view(5, 3)  # fmt: skip
    assert ps.shape == (5, 3) and np.allclose(ps, raw.numpy(), atol=1e-6)
    assert ((ps >= 0) & (ps <= 1)).all()


def test_selection_keeps_the_best_scored_candidates():
    model = CentroidDistance()
    obj, G, H, _, _ = _scene(1, M=12, N=4)
    sel = select_grasps(model, obj, G, H, top=3, aggregate="mean")
    worst = select_grasps(model, obj, G, H, top=3, aggregate="min")
    assert sel.pair_scores.shape == (12, 4) and sel.scores.shape == (12,)
    assert np.allclose(sel.scores, sel.pair_scores.mean(1))
    assert np.allclose(worst.scores, sel.pair_scores.min(1))
    assert (worst.scores <= sel.scores + 1e-7).all()  # min <= mean
    for s in (sel, worst):
        assert len(s.indices) == 3
        rest = np.setdiff1d(np.arange(12), s.indices)
        assert s.scores[s.indices].min() >= s.scores[rest].max()
        assert (np.diff(s.scores[s.indices]) <= 0).all()  # best first
    # the known scorer prefers candidates far from every hand: check against the geometry
    d = np.linalg.norm(G.mean(1)[:, None] - H.mean(1)[None], axis=-1)
    assert sel.indices[0] == int(np.argmax(d.mean(1)))
    assert worst.indices[0] == int(np.argmax(d.min(1)))
    assert len(select_grasps(model, obj, G, H, top=50).indices) == 12
    with pytest.raises(ConfigError):
        select_grasps(model, obj, G, H, aggregate="max")
    with pytest.raises(ConfigError):
        aggregate_scores(sel.pair_scores, "median")
    with pytest.raises(DataError):
        select_grasps(model, obj, G[:, :, :2], H)


def test_axis_angle_matches_scipy():
    from scipy.spatial.transform import Rotation

    w = np.random.default_rng(2).normal(size=(6, 3)) * np.array([[1], [0.1], [1e-5], [2], [0], [3]])
    R = axis_angle_matrix(torch.as_tensor(w)).numpy()
    assert np.allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-10)


def test_refine_raises_the_score_and_respects_the_collision_check():
    from cograsp.datagen.gripper import load_gripper

    gripper = load_gripper("robotiq_2f85")
    model = CentroidDistance()
    rng = np.random.default_rng(3)
    obj = (rng.normal(size=(64, 3)) * 0.03).astype(np.float32)
    hands = (rng.normal(size=(2, 32, 3)) * 0.01 + np.array([0.0, 0.0, 0.12])).astype(np.float32)
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[:, :3, 3] = [[0.0, 0.0, -0.02], [0.01, 0.0, -0.03]]
    openings = np.array([0.04, 0.05])
    kw = dict(steps=15, lr=2e-3, n_gripper_points=64, max_translation=0.02)
    ref = refine(model, obj, hands, poses, openings, gripper, **kw)
    assert ref.accepted.all() and (ref.scores_after > ref.scores_before).all()
    R = ref.poses[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert (np.linalg.norm(ref.poses[:, :3, 3] - poses[:, :3, 3], axis=1) <= 0.02 + 1e-6).all()
    blocked = refine(model, obj, hands, poses, openings, gripper,
                     collision_free=lambda p, o: np.array([False, True]), **kw)  # fmt: skip
    assert blocked.accepted.tolist() == [False, True]
    assert np.array_equal(blocked.poses[0], poses[0])
    assert blocked.scores_after[0] == blocked.scores_before[0]


def _records(n_objects: int = 3, M: int = 12, N: int = 4):
    out = []
    for k in range(n_objects):
        obj, G, H, ag, ah = _scene(10 + k, M=M, N=N)
        q = np.random.default_rng(k).random(M)
        out.append(EvalObject(f"test/o-{k}", obj, G, ag, q, H, ah))
    return out


def test_oracle_order_prefers_positive_pairs():
    labels = np.array([[0, 0], [1, 1], [1, 0], [1, 0]], bool)
    S_d = np.array([[1.0, 1], [2, 2], [3, 3], [1, 1]])
    S_a = np.zeros((4, 2))
    assert oracle_order(labels, S_d, S_a).tolist() == [1, 2, 3, 0]


def test_table1_has_four_finite_methods_and_the_oracle_beats_random(tmp_path):
    net = PruningNet(TINY, generator=torch.Generator().manual_seed(0))
    recs = _records()
    res = evaluate_table1(recs, net, top=1, rng=np.random.default_rng(0))
    here = [m for m in METHODS if m != "cograsp_oracle_region"]  # no oracle-region hands given
    assert set(res["methods"]) == set(here)
    for m in here:
        r = res["methods"][m]
        assert r["pairs"] == 3 * 4
        for k in ("S_a", "S_a_abs", "S_d", "S_n", "positive_fraction"):
            assert np.isfinite(r[k]["mean"]) and np.isfinite(r[k]["std"]) and r[k]["std"] >= 0
    pf = {m: res["methods"][m]["positive_fraction"]["mean"] for m in here}
    assert pf["oracle"] >= pf["random"] and pf["oracle"] >= max(pf.values()) - 1e-12
    # the robot-centric baseline takes the highest quality
    for rec, row in zip(recs, res["per_object"], strict=True):
        assert row["robot_centric"]["indices"] == [int(np.argmax(rec.quality))]
    lm = res["label_metrics"]
    assert lm["n"] == 3 * 12 * 4 and 0 <= lm["accuracy"] <= 1
    # the same rng seed gives the same random picks
    again = evaluate_table1(recs, net, top=1, rng=np.random.default_rng(0))
    assert [r["random"]["indices"] for r in again["per_object"]] == [
        r["random"]["indices"] for r in res["per_object"]
    ]
    md, js = write_table1(res, tmp_path)
    text = md.read_text()
    assert all(f"| {METHOD_NAMES[m]} " in text for m in here)
    assert METHOD_NAMES["cograsp_oracle_region"] not in text
    # the paper's rows beside ours, its S_a in the |a_g.a_h| column
    assert "| paper: CoGrasp (simulation, 92 objects, 4 hands per scene) | — | 0.675 ± 0.21 | 0.129 ± 0.05 | 0.037 ± 0.04 |" in text
    assert "| paper: PointNetGPD (simulation, 92 objects, 4 hands per scene) | — | 0.492 ± 0.27 | 0.128 | 0.013 |" in text
    assert "test/o-0" in text and set(PAPER_TABLE1) == {"CoGrasp", "Contact-GraspNet", "PointNetGPD"}
    doc = json.loads(js.read_text())
    assert doc["methods"]["oracle"]["pairs"] == 12
    with pytest.raises(DataError):
        evaluate_table1([], net, rng=np.random.default_rng(0))
    bad = EvalObject("x", recs[0].object_points, recs[0].gripper_points, recs[0].gripper_approach,
                     recs[0].quality[:3], recs[0].hand_points, recs[0].hand_approach)  # fmt: skip
    with pytest.raises(DataError, match="quality"):
        evaluate_table1([bad], net, rng=np.random.default_rng(0))


def test_the_two_S_a_conventions_on_hand_computed_cases():
    """S_a = -(a_g . a_h) (the paper's formula) and |a_g . a_h| (the released code), per
    selected grasp over the fresh hands, by hand: a_h = z and (0.6, 0, 0.8);
    a_g = z -> dots (1, 0.8): S_a -0.9, |.| 0.9; a_g = -z -> (-1, -0.8): 0.9, 0.9;
    a_g = x -> (0, 0.6): -0.3, 0.3."""
    obj, G, H, _, _ = _scene(0, M=3, N=2)
    ag = np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0]])
    ah = np.array([[0, 0, 1.0], [0.6, 0, 0.8]])
    net = PruningNet(TINY, generator=torch.Generator().manual_seed(0))
    expected = {0: (-0.9, 0.9), 1: (0.9, 0.9), 2: (-0.3, 0.3)}
    for best, (signed, absolute) in expected.items():
        q = np.full(3, 0.1)
        q[best] = 1.0  # the robot-centric row takes this candidate
        res = evaluate_table1([EvalObject("t/o", obj, G, ag, q, H, ah)], net, top=1,
                              rng=np.random.default_rng(0))
        row = res["per_object"][0]["robot_centric"]
        assert row["indices"] == [best]
        assert row["S_a"] == pytest.approx(signed) and row["S_a_abs"] == pytest.approx(absolute)
        m = res["methods"]["robot_centric"]
        assert m["S_a"]["std"] == pytest.approx(0.1 if best < 2 else 0.3)


def test_oracle_region_row_uses_its_own_hands():
    """CoGrasp selects against the hands it is given; the oracle-region row against the
    region hands: a scorer that prefers far gripper/hand centroids picks differently for two
    hand sets on opposite sides."""
    obj, G, H, ag, ah = _scene(3, M=8, N=4)
    q = np.zeros(8)
    side = np.sign(G.mean(1)[:, 0])
    blind = np.tile(np.array([0.1, 0, 0], np.float32), (2, 16, 1))  # hands at +x
    region = -blind  # hands at -x
    rec = EvalObject("t/o", obj, G, ag, q, H, ah, select_hand_points=blind,
                     oracle_region_hand_points=region)
    res = evaluate_table1([rec], CentroidDistance(), top=1, rng=np.random.default_rng(0))
    row = res["per_object"][0]
    assert set(res["methods"]) == set(METHODS)
    assert side[row["cograsp"]["indices"][0]] < 0 < side[row["cograsp_oracle_region"]["indices"][0]]


def test_quality_gate_keeps_the_best_share_and_selection_stays_inside_it():
    from cograsp.training.select import gated_top, quality_gate

    q = np.array([0.1, 0.9, 0.5, 0.9, 0.3])
    assert quality_gate(q, 1.0).tolist() == [True] * 5
    assert quality_gate(q, 0.4).tolist() == [False, True, False, True, False]  # ceil(2.0) = 2, ties to the lower row
    assert quality_gate(q, 0.5).tolist() == [False, True, True, True, False]  # ceil(2.5) = 3
    assert quality_gate(q, 0.01).sum() == 1
    scores = np.array([0.99, 0.2, 0.7, 0.1, 0.95])
    assert gated_top(scores, 2, None).tolist() == [0, 4]
    assert gated_top(scores, 2, quality_gate(q, 0.5)).tolist() == [2, 1]
    with pytest.raises(ConfigError):
        quality_gate(q, 0.0)
    obj, G, H, ag, ah = _scene(1, M=5)
    net = CentroidDistance()
    all_ = select_grasps(net, obj, G, H, top=5)
    gated = select_grasps(net, obj, G, H, top=5, eligible=quality_gate(q, 0.5))
    assert set(gated.indices.tolist()) == {1, 2, 3} and len(all_.indices) == 5
    np.testing.assert_array_equal(gated.scores, all_.scores)  # every candidate still scored
    # scoring only the gate's candidates (what infer does): the same picks, NaN outside it
    only = select_grasps(net, obj, G, H, top=5, eligible=quality_gate(q, 0.5), score_all=False)
    np.testing.assert_array_equal(only.indices, gated.indices)
    inside = quality_gate(q, 0.5)
    # (equal up to float32 rounding: the batches hold other pairs)
    np.testing.assert_allclose(only.pair_scores[inside], all_.pair_scores[inside], rtol=0, atol=1e-6)
    assert np.isnan(only.pair_scores[~inside]).all() and np.isnan(only.scores[~inside]).all()


# -- which net, and which objects a table may report ----------------------------------------

def _net_with_split(folder, split: dict, *, card: bool = False):
    """An empty checkpoint file with its split: split.json beside it, or a card <name>.json."""
    folder.mkdir(parents=True, exist_ok=True)
    ckpt = folder / ("net.pt" if card else "best.pt")
    ckpt.write_bytes(b"")
    (ckpt.with_suffix(".json") if card else folder / "split.json").write_text(json.dumps(split))
    return ckpt


def test_report_objects_are_the_splits_test_objects_or_everything_a_pretrained_net_never_saw(tmp_path):
    from cograsp.training.stage import refuse_seen, report_objects, seen_objects

    split = {"train_objects": ["a", "b"], "val_objects": ["c"], "test_objects": ["d"]}
    run_net = _net_with_split(tmp_path / "run", split)
    shipped = _net_with_split(tmp_path / "shipped", {**split, "pretrained": True}, card=True)
    available = ["a", "c", "d", "e"]
    assert seen_objects(run_net) == seen_objects(shipped) == {"a", "b", "c"}
    # a run's own net: its split's test objects only ("e" was never labelled when it trained)
    assert report_objects(run_net, available) == ["d"]
    # the shipped net was trained elsewhere: every object it never saw is a test object
    assert report_objects(shipped, available) == ["d", "e"]
    refuse_seen(shipped, ["d", "e"])
    with pytest.raises(DataError, match="trained on or chose its checkpoint with a, c"):
        refuse_seen(shipped, ["a", "c", "e"])
    # a folds map checks per object (checkpoint_for), a net without a split knows nothing
    assert seen_objects(tmp_path / "folds.json") == set()
    bare = tmp_path / "bare" / "x.pt"
    bare.parent.mkdir()
    bare.write_bytes(b"")
    assert seen_objects(bare) == set()


def test_resolve_checkpoint_reads_empty_as_the_shipped_net_and_a_folder_as_its_training(tmp_path):
    from cograsp.training.stage import resolve_checkpoint, shipped_checkpoint

    assert resolve_checkpoint("") == resolve_checkpoint(None) == shipped_checkpoint()
    run = tmp_path / "run"
    (run / "training" / "checkpoints").mkdir(parents=True)
    assert resolve_checkpoint(run) == run / "training" / "checkpoints" / "best.pt"
    (run / "training" / "folds").mkdir()
    (run / "training" / "folds" / "folds.json").write_text("{}")
    assert resolve_checkpoint(str(run)) == run / "training" / "folds" / "folds.json"
    assert resolve_checkpoint(tmp_path / "x.pt") == tmp_path / "x.pt"


def test_the_shipped_net_loads_and_its_card_names_what_it_saw():
    """The pretrained net: loads, ~0.4 MB, and its card lists its objects, none of them the
    embedded default set (seed 0), so the main job's tables report objects it never saw."""
    from cograsp.config import DEFAULT_BUILTIN
    from cograsp.training.stage import report_objects, seen_objects, shipped_checkpoint
    from cograsp.training.train import load_model

    ckpt = shipped_checkpoint()
    card = json.loads(ckpt.with_suffix(".json").read_text())
    assert card["pretrained"] is True and card["command"].startswith("python -m cograsp.training.pretrain")
    model = load_model(ckpt)
    assert model.n_parameters() == card["parameters"] and ckpt.stat().st_size < 1_000_000
    seen = seen_objects(ckpt)
    assert seen and not seen & set(DEFAULT_BUILTIN)
    assert not set(card["test_objects"]) & seen
    assert report_objects(ckpt, list(DEFAULT_BUILTIN)) == list(DEFAULT_BUILTIN)
    assert 0.5 < card["test"]["all"]["auroc"] <= 1.0


def test_the_pretraining_recipe_never_takes_the_embedded_default_set():
    from cograsp.training.pretrain import procedural_ids

    ids = procedural_ids((1, 2))
    assert "builtin/mug-1" in ids and "builtin/clamp-2" in ids and len(ids) == 2 * 14
    assert not any(i.endswith("-0") for i in ids)
    with pytest.raises(DataError, match="seed 0 is the embedded default set"):
        procedural_ids((0, 1))


def test_an_object_with_no_robot_grasp_gets_an_empty_selection_under_folds(tmp_path):
    """"No grasp fits" objects have no pairs, so no fold holds them out; their selection is
    empty rather than an error (it failed the YCB cross-validation's select for two cans)."""
    from types import SimpleNamespace

    from cograsp.config import build_config
    from cograsp.training.stage import select_stage

    folds = tmp_path / "folds.json"
    folds.write_text(json.dumps({"folds": 2, "entries": [], "test_objects": {"a": 0}}))
    cfg = build_config(preset="tiny", explicit={"select": {"checkpoint": str(folds)}})
    files = {"robot": ({"poses": np.zeros((0, 4, 4)), "openings": np.zeros(0), "quality": np.zeros(0)},
                       {"gripper_id": "robotiq_2f85"}),
             "completion": ({"points": np.zeros((512, 3)), "normals": np.zeros((512, 3))}, {})}
    ctx = SimpleNamespace(unit="ycb/002_master_chef_can", cfg=cfg, read=lambda kind: files[kind])
    product = select_stage(ctx)
    assert product.arrays["indices"].shape == (0,) and product.arrays["poses"].shape == (0, 4, 4)
    assert product.attrs["checkpoint"] == str(folds)
    with pytest.raises(DataError, match="a test object of no fold"):  # with grasps it must be held out
        files["robot"][0]["poses"] = np.zeros((1, 4, 4))
        select_stage(ctx)
