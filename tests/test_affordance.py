"""The human-grasp region predictor: its interpolation kernel and weighted AUROC against slow
references, the canonical frame's invariances, the shipped checkpoint's provenance and quality
on held-out procedural instances, the hand stage's region choice, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cograsp.errors import DataError
from cograsp.training import affordance as A
from cograsp.training.ops import interpolate_knn, interpolate_knn_ref
from cograsp.training.train import auroc

TINY = A.RegionNetSettings(sa1_centres=32, sa1_k=8, sa2_centres=8, sa2_k=8, sa1_mlp=(8, 16),
                           sa2_mlp=(16, 16), global_mlp=(16,), fp2_mlp=(16,), fp1_mlp=(16,), fp0_mlp=(8,))


@pytest.mark.parametrize("k", [1, 3])
def test_interpolation_equals_reference(k):
    g = torch.Generator().manual_seed(0)
    dense, sparse = torch.randn(3, 200, 3, generator=g), torch.randn(3, 40, 3, generator=g)
    feat = torch.randn(3, 40, 5, generator=g)
    fast = interpolate_knn(dense, sparse, feat, k)
    assert fast.shape == (3, 200, 5)
    assert torch.allclose(fast, interpolate_knn_ref(dense, sparse, feat, k), atol=1e-5)


def test_interpolation_golden_case():
    # a dense point on a sparse one takes its feature; one midway between two takes their mean
    sparse = torch.tensor([[[0.0, 0, 0], [2.0, 0, 0], [10.0, 0, 0]]])
    feat = torch.tensor([[[1.0], [3.0], [100.0]]])
    dense = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]])
    out = interpolate_knn(dense, sparse, feat, k=2)[0, :, 0]
    assert out[0] == pytest.approx(1.0, abs=1e-6) and out[1] == pytest.approx(2.0, abs=1e-6)
    with pytest.raises(DataError, match="features"):
        interpolate_knn(dense, sparse, feat[:, :2], k=2)


def test_weighted_auroc_golden_and_against_replication():
    score = np.array([0.1, 0.4, 0.35, 0.8])
    labels = np.array([False, False, True, True])
    # pairs (pos, neg): 0.35>0.1, 0.35<0.4, 0.8>0.1, 0.8>0.4 -> 3 of 4
    assert A._weighted_auroc(score, labels, np.ones(4)) == pytest.approx(0.75)
    assert A._weighted_auroc(score, labels, np.ones(4)) == pytest.approx(auroc(score, labels))
    # integer weights equal the unweighted AUROC of the items repeated that often (ties included)
    rng = np.random.default_rng(1)
    s = np.round(rng.random(60), 1)
    y = rng.random(60) < 0.4
    w = rng.integers(1, 4, 60)
    assert A._weighted_auroc(s, y, w.astype(float)) == pytest.approx(auroc(np.repeat(s, w), np.repeat(y, w)))


def _bumpy_cloud(n=1500, seed=0):
    """Points and normals of an asymmetric ellipsoid with a bump (a stable canonical frame)."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    axes = np.array([0.12, 0.05, 0.02])
    bump = 1 + 0.8 * np.exp(-((u[:, 0] - 1) ** 2) / 0.1)
    p = u * axes * bump[:, None]
    return p, u / axes  # unnormalised normals of the ellipsoid (enough for an invariance test)


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_prediction_is_invariant_to_pose_and_point_order():
    p, n = _bumpy_cloud()
    net = A.RegionNet(TINY, generator=torch.Generator().manual_seed(0)).eval()
    base = A.predict_points(net, p, n, n_points=len(p))
    rot, shift = _rotation(3), np.array([0.3, -1.0, 0.5])
    moved = A.predict_points(net, p @ rot.T + shift, n @ rot.T, n_points=len(p))
    assert np.allclose(base, moved, atol=1e-4)
    perm = np.random.default_rng(2).permutation(len(p))
    assert np.allclose(A.predict_points(net, p[perm], n[perm], n_points=len(p)), base[perm], atol=1e-4)
    # the canonical frame is proper and puts the longest extent on x
    frame, scale = A.canonical_frame(p)
    assert np.linalg.det(frame[:3, :3]) == pytest.approx(1.0)
    assert abs(frame[:3, 0] @ [1, 0, 0]) > 0.99 and scale == pytest.approx(np.linalg.norm(p - p.mean(0), axis=1).max())


@pytest.mark.parametrize("completion,name", [("oracle", "region_net.pt"), ("learned", "region_net_camera.pt")])
def test_shipped_predictor_never_saw_the_default_set_or_ycb_and_finds_handles(completion, name):
    """Provenance from the checkpoint itself, and quality on instances it never saw: mean
    per-point AUROC over one fresh instance per region family (mesh clouds: the camera's
    predictor is trained on them too, beside learned completions)."""
    m = A.load_region_model(completion=completion)
    assert m.path == A.shipped_model_path(completion) and m.path.name == name and 0 < m.threshold < 1
    seen = m.train_objects + m.val_objects
    assert seen and not any(o.endswith("-0") or o.startswith("ycb/") for o in seen)
    fresh = A.procedural_samples([987_654], 1024, np.random.default_rng(0))
    assert not {s.object_id for s in fresh} & set(seen)
    scores = [A.region_metrics(A.predict_points(m.net, s.points, s.normals), s.labels, m.threshold)
              for s in fresh]
    assert np.mean([s["auroc"] for s in scores]) > 0.85
    assert np.mean([s["iou"] for s in scores]) > 0.5


def test_training_writes_a_checkpoint_that_loads_and_refuses_overlap(tmp_path):
    rng = np.random.default_rng(0)
    train = A.procedural_samples([1000, 1001], 256, rng, families=["mug", "knife"])
    val = A.procedural_samples([50_000], 256, rng, families=["mug", "knife"])
    settings = A.RegionTrainSettings(epochs=1, batch=4, n_points=128, net=TINY)
    doc = A.train_region_net(train, val, tmp_path / "r.pt", settings)
    assert doc["train_objects"] == ["builtin/knife-1000", "builtin/knife-1001", "builtin/mug-1000", "builtin/mug-1001"]
    assert (tmp_path / "r.json").is_file() and 0 < doc["threshold"] < 1
    m = A.load_region_model(tmp_path / "r.pt")
    pred = A.predict_region(m, val[0].points, val[0].normals, *_mesh("mug", 50_000))
    assert pred["face_prob"].shape == pred["mask"].shape and 0 <= pred["share"] <= 1
    with pytest.raises(DataError, match="both trained on and validated on"):
        A.train_region_net(train, train[:1], tmp_path / "x.pt", settings)


def _mesh(family, seed):
    from cograsp.datasets.procedural import generate

    pm = generate(family, seed)
    return pm.vertices, pm.faces


def test_bad_input_names_the_problem(tmp_path):
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="broken.pt"):
        A.load_region_model(bad)
    with pytest.raises(DataError, match="no human-grasp region predictor"):
        A.load_region_model(tmp_path / "missing.pt")
    p, n = _bumpy_cloud(100)
    p[3, 1] = np.nan
    net = A.RegionNet(TINY)
    with pytest.raises(DataError, match="NaN"):
        A.predict_points(net, p, n)
    with pytest.raises(DataError, match="normals"):
        A.predict_points(net, p[:50], n[:40])


class _Rec:
    def __init__(self, source, mask):
        self.region_source, self.region_mask = source, np.asarray(mask, bool)


@pytest.mark.parametrize("source,mask,choice,expected", [
    ("parts", [1, 0, 0], "auto", ("annotation", [1, 0, 0])),
    ("annotation", [1, 0, 0], "auto", ("annotation", [1, 0, 0])),
    ("anywhere", [0, 0, 0], "auto", ("anywhere", None)),
    ("none", [0, 0, 0], "auto", ("predicted", [0, 1, 1])),
    ("parts", [1, 0, 0], "predicted", ("predicted", [0, 1, 1])),
    ("anywhere", [0, 0, 0], "predicted", ("predicted", [0, 1, 1])),
    ("parts", [1, 0, 0], "annotated", ("annotation", [1, 0, 0])),
    ("none", [0, 0, 0], "annotated", ("none", None)),
    ("parts", [1, 0, 0], "none", ("none", None)),
])
def test_hands_region_choice(source, mask, choice, expected):
    from cograsp.datagen.grasps import hands_region

    region, got = hands_region(_Rec(source, mask), np.array([0, 1, 1], bool), choice)
    assert got == expected[0]
    assert (region is None) if expected[1] is None else np.array_equal(region, np.asarray(expected[1], bool))
    # an empty prediction steers nothing
    if expected[0] == "predicted":
        assert hands_region(_Rec(source, mask), np.zeros(3, bool), choice) == (None, "none")


def test_regions_evaluate_scores_unseen_ycb_objects_and_refuses_seen_ones(ycb_root, tmp_path):
    from typer.testing import CliRunner

    from cograsp.cli import app

    res = CliRunner().invoke(app, ["regions", "evaluate", "--ycb", str(ycb_root), "--out", str(tmp_path / "r"),
                                   "--objects", "032_knife,013_apple"])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "r" / "regions.json").read_text())
    knife, apple = doc["objects"]["032_knife"], doc["objects"]["013_apple"]
    assert knife["kind"] == "region" and 0 <= knife["iou"] <= 1 and 0 <= knife["auroc"] <= 1
    assert apple["kind"] == "anywhere" and "auroc" not in apple
    assert (tmp_path / "r" / "032_knife.png").stat().st_size > 10_000
    assert "| 032_knife | handle | knife |" in (tmp_path / "r" / "regions.md").read_text()
    # a predictor that trained on the knife is refused for scoring it
    from cograsp.datasets.regions import _load_scan, region_mask

    v, f = _load_scan(ycb_root, "032_knife")
    rng = np.random.default_rng(0)
    train = [A.mesh_sample("ycb/032_knife", v, f, region_mask("032_knife", v, f), 256, rng)]
    val = A.procedural_samples([50_000], 256, rng, families=["knife"])
    A.train_region_net(train, val, tmp_path / "k.pt", A.RegionTrainSettings(epochs=1, batch=2, n_points=128, net=TINY))
    res = CliRunner().invoke(app, ["regions", "evaluate", "--ycb", str(ycb_root), "--out", str(tmp_path / "s"),
                                   "--objects", "032_knife", "--model", str(tmp_path / "k.pt")])
    assert res.exit_code != 0 and "trained or validated on 032_knife" in res.output


def test_a_changed_model_file_makes_the_model_stages_stale(tmp_path):
    """The human-region and learned-complete stages load a model file: its content is part of
    their config hash, so a retrained checkpoint at the same path recomputes their files."""
    import hashlib

    from cograsp.config import build_config
    from cograsp.stages import STAGES, config_hash, load_stages, model_fingerprint

    load_stages()
    model = tmp_path / "net.pt"
    model.write_bytes(b"first")
    assert model_fingerprint(str(model), "unused") == hashlib.sha256(b"first").hexdigest()
    assert model_fingerprint(str(tmp_path / "none.pt"), "unused").startswith("missing:")
    cfg = build_config(explicit={"region": {"model": str(model)},
                                 "complete": {"method": "learned", "model": str(model)}})
    before = {name: config_hash(cfg, STAGES[name]) for name in ("human-region", "complete", "render")}
    model.write_bytes(b"second, retrained")
    after = {name: config_hash(cfg, STAGES[name]) for name in before}
    assert after["human-region"] != before["human-region"] and after["complete"] != before["complete"]
    assert after["render"] == before["render"]  # stages without a model file are unaffected
    # the oracle completion reads no model: its hash does not follow the file
    oracle = build_config(base=cfg, explicit={"complete": {"method": "oracle"}})
    h = config_hash(oracle, STAGES["complete"])
    model.write_bytes(b"third")
    assert config_hash(oracle, STAGES["complete"]) == h


def test_a_cloud_point_takes_the_label_of_the_nearest_surface():
    """Hand-computed: a 10 cm box whose top face is the region; points just off (or inside,
    near) the top are in it, points near the bottom or a side are not, whatever their offset."""
    import trimesh

    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    top = box.face_normals[:, 2] > 0.5
    pts = np.array([[0, 0, 0.053],     # 3 mm above the top
                    [0.01, -0.02, 0.04],  # inside, 1 cm under the top (4 cm from any side)
                    [0, 0, -0.052],    # under the bottom
                    [0.054, 0, 0.0],   # off a side, level with the centre
                    [0.048, 0, 0.035]])  # inside, nearer the side (2 mm) than the top (1.5 cm)
    got = A.label_cloud(pts, box.vertices, box.faces, top, np.random.default_rng(0))
    assert got.tolist() == [True, True, False, False, False]


def test_camera_clouds_are_learned_completions_of_rendered_views_labelled_from_the_mesh(tmp_path, monkeypatch):
    """The camera predictor's extra training clouds (`regions train --camera-per-family`), for
    one family: a mug from the training seeds and one from the validation seeds, rendered alone
    and in a scene together, completed by the shipped net, in the mug's frame, labelled from its
    mesh: the handle's points are the labelled ones, the clouds lie on the mug (in the run's
    object frame), their sources are recorded and reported by source after training (~20 s)."""
    from scipy.spatial import cKDTree

    from cograsp.records import ObjectRecord
    from cograsp.run import RunFolder
    from cograsp.store import read_file

    monkeypatch.setattr(A, "region_families", lambda: ("mug",))
    train, val = A.camera_train_val(tmp_path, 1, 1, np.random.default_rng(0), n_points=512, workers=1)
    assert {s.object_id for s in train} == {"builtin/mug-20000"} and {s.object_id for s in val} == {"builtin/mug-60000"}
    assert {s.source for s in train} == {s.source for s in val} == {"view", "scene"}
    assert sum(s.source == "view" for s in train) == A.CAMERA_VIEWS
    rec = ObjectRecord.from_arrays(*read_file(RunFolder(tmp_path / "run").path("builtin/mug-20000", "object"), "object"))
    surf, _, face = A.sample_surface(rec.vertices, rec.faces, 20_000, np.random.default_rng(1))
    handle = surf[rec.region_mask[face]]
    on_handle_labels = []
    for s in train:
        assert s.points.shape == s.normals.shape == (512, 3) and s.labels.shape == (512,)
        d_surface = cKDTree(surf).query(s.points)[0]
        assert np.median(d_surface) < 0.004  # in the mug's own frame, on it (1.6-1.7 mm measured)
        d_handle = cKDTree(handle).query(s.points)[0]
        near = d_surface < 0.003  # points close to the true surface take the mesh's label
        on_handle_labels.append(s.labels[near & (d_handle < 0.001)])
        assert not s.labels[near & (d_handle > 0.01)].any()
    on_handle_labels = np.concatenate(on_handle_labels)  # (where handle meets body: either way)
    assert len(on_handle_labels) >= 10 and on_handle_labels.mean() >= 0.9
    mesh_val = A.procedural_samples([50_000], 256, np.random.default_rng(2), families=["mug"])
    settings = A.RegionTrainSettings(epochs=1, batch=4, n_points=128, net=TINY)
    doc = A.train_region_net(train, val + mesh_val, tmp_path / "r.pt", settings, data={"camera_per_family": 1})
    assert doc["data"] == {"camera_per_family": 1} and set(doc["val_by_source"]) == {"mesh", "view", "scene"}
    assert doc["val_objects"] == ["builtin/mug-50000", "builtin/mug-60000"]


def test_camera_frames_get_the_camera_predictor_by_default():
    """With region.model empty, infer on a learned completion (and so evaluate scenes) loads the
    shipped camera predictor, while a run's human-region stage keeps the mesh one for every
    completion method; a configured model is used everywhere."""
    from cograsp.config import build_config
    from cograsp.datagen.grasps import region_fingerprint
    from cograsp.labelers.scene_picks import scene_fingerprint
    from cograsp.stages import model_fingerprint

    camera, mesh = model_fingerprint("", "region_net_camera.pt"), model_fingerprint("", "region_net.pt")
    assert camera != mesh and not camera.startswith("missing:")
    for method in ("learned", "oracle"):
        assert region_fingerprint(build_config(explicit={"complete": {"method": method}})) == mesh
    assert A.shipped_name("learned") == "region_net_camera.pt"
    assert A.shipped_name("partial") == A.shipped_name("oracle") == "region_net.pt"
    learned_only = build_config(explicit={"scene_check": {"completions": ["learned"]}})
    assert camera in scene_fingerprint(learned_only) and mesh not in scene_fingerprint(learned_only)
    both = build_config(explicit={"scene_check": {"completions": ["learned", "partial"]}})
    assert camera in scene_fingerprint(both) and mesh in scene_fingerprint(both)
    mine = str(A.shipped_model_path())
    for method in ("learned", "oracle"):
        assert A.load_region_model(mine, completion=method).path == Path(mine)
    assert A.load_region_model(completion="learned").path.name == "region_net_camera.pt"
