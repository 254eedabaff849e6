"""Training: metrics, balance, seeding, checkpoints, resume, splits and 2-process DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cograsp.errors import ConfigError, DataError
from cograsp.training.pointnet import NetSettings
from cograsp.training.train import (
    BalancedSampler,
    SyntheticPairs,
    TrainSettings,
    auroc,
    auroc_ref,
    classification_metrics,
    collate_pairs,
    load_checkpoint,
    load_model,
    pair_rotations,
    predict_pairs,
    rotate_pairs,
    train,
)

TINY = NetSettings(sa1_centres=32, sa1_k=8, sa1_radius=0.4, sa1_mlp=(16, 32), sa2_centres=8,
                   sa2_k=8, sa2_radius=0.8, sa2_mlp=(32, 64), global_mlp=(64,), head=(32,))  # fmt: skip
PTS = {"n_gripper_points": 32, "n_hand_points": 32, "n_object_points": 64}


def _data(n: int, seed: int) -> SyntheticPairs:
    return SyntheticPairs(n, seed=seed, **PTS)


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path)["model"]


def test_auroc_matches_brute_force_with_ties():
    rng = np.random.default_rng(0)
    for _ in range(5):
        s = rng.integers(0, 6, 80).astype(float)  # many ties
        y = rng.random(80) < 0.3
        assert auroc(s, y) == pytest.approx(auroc_ref(s, y), abs=1e-12)
    s = rng.random(200)
    y = rng.random(200) < 0.5
    assert auroc(s, y) == pytest.approx(auroc_ref(s, y), abs=1e-12)
    assert auroc(y.astype(float), y) == 1.0 and auroc(-y.astype(float), y) == 0.0
    assert np.isnan(auroc(s, np.ones(200, bool)))


def test_classification_metrics_counts():
    p = np.array([0.9, 0.8, 0.2, 0.6, 0.1])
    y = np.array([1, 0, 1, 1, 0])
    m = classification_metrics(p, y, 0.5)  # tp 2, fp 1, fn 1, tn 1
    assert m["accuracy"] == pytest.approx(3 / 5)
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(2 / 3)
    assert m["f1"] == pytest.approx(2 / 3) and m["n"] == 5 and m["positives"] == 3


def test_balanced_sampler_is_balanced_seeded_and_sharded():
    labels = np.r_[np.ones(20), np.zeros(180)]
    s = BalancedSampler(labels, seed=3, num_samples=4000)
    s.set_epoch(1)
    draws = list(s)
    assert abs(labels[draws].mean() - 0.5) < 0.05
    assert draws == list(s)  # same epoch, same draws
    s.set_epoch(2)
    assert draws != list(s)
    r0 = BalancedSampler(labels, seed=3, rank=0, world=2, num_samples=4000)
    r1 = BalancedSampler(labels, seed=3, rank=1, world=2, num_samples=4000)
    for r in (r0, r1):
        r.set_epoch(1)
    merged = [v for pair in zip(list(r0), list(r1), strict=True) for v in pair]
    assert merged == draws


def test_loss_falls_on_a_learnable_rule(tmp_path):
    cfg = TrainSettings(epochs=8, batch_size=16, lr=5e-3, net=TINY, **PTS)
    res = train(_data(64, 0), None, cfg, tmp_path / "run")
    losses = [h["train_loss"] for h in res.history]
    assert np.mean(losses[-2:]) < losses[0] - 0.05, losses
    assert res.steps == 8 * 4


def test_same_seed_same_weights_and_resume_continues_the_run(tmp_path):
    cfg2 = TrainSettings(epochs=2, batch_size=16, net=TINY, **PTS)
    cfg1 = TrainSettings(epochs=1, batch_size=16, net=TINY, **PTS)
    tr, va = _data(48, 0), _data(16, 1)
    events = []
    a = train(tr, va, cfg2, tmp_path / "a", progress=events.append)
    b = train(tr, va, cfg2, tmp_path / "b")
    train(tr, va, cfg1, tmp_path / "c")
    c = train(tr, va, cfg2, tmp_path / "c", resume=True)
    wa, wb, wc = (_weights(r.last_checkpoint) for r in (a, b, c))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)  # determinism
    assert all(torch.equal(wa[k], wc[k]) for k in wa)  # resume == uninterrupted
    assert c.steps == a.steps == 6 and [h["epoch"] for h in c.history] == [0, 1]
    # progress: one event per step and per epoch, with finite losses
    assert [e.kind for e in events].count("step") == 6
    assert [e.kind for e in events].count("epoch") == 2
    assert all(np.isfinite(e.loss) for e in events)
    # files: checkpoints load with weights_only, metrics JSON, learning curves PNG
    ck = torch.load(a.last_checkpoint, weights_only=True)
    assert set(ck) >= {"model", "optim", "epoch", "settings", "metrics"} and ck["epoch"] == 1
    # files are numbered from 1, as the log numbers epochs: two epochs give 0001 and 0002
    names = sorted(p.name for p in (tmp_path / "a/checkpoints").glob("epoch-*.pt"))
    assert names == ["epoch-0001.pt", "epoch-0002.pt"] and a.best_checkpoint.is_file()
    doc = json.loads(a.metrics_path.read_text())
    assert len(doc["history"]) == 2 and "val_auroc" in doc["history"][0]
    assert a.curves_path.read_bytes()[:4] == b"\x89PNG"
    model = load_model(a.last_checkpoint)
    assert not model.training


def test_pair_rotations_are_rotations_of_their_mode():
    rng = np.random.default_rng(0)
    for mode in ("yaw", "rotation"):
        r = pair_rotations(rng, 500, mode)
        assert r.shape == (500, 3, 3)
        assert np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-12)
        assert np.allclose(np.linalg.det(r), 1.0)
    yaw = pair_rotations(rng, 500, "yaw")
    assert np.allclose(yaw[:, 2], [0, 0, 1]) and np.allclose(yaw[:, :, 2], [0, 0, 1])  # z kept
    # uniform over SO(3): the image of a fixed axis is uniform on the sphere (mean ~0, and
    # its z uniform on [-1, 1]: the share above 0.5 is 1/4)
    z = pair_rotations(np.random.default_rng(1), 20_000, "rotation")[:, :, 2]
    assert np.abs(z.mean(0)).max() < 0.02 and abs((z[:, 2] > 0.5).mean() - 0.25) < 0.01
    a = np.random.default_rng(2).uniform(0, 2 * np.pi, 20_000)  # yaw angles uniform
    got = np.arctan2(pair_rotations(np.random.default_rng(2), 20_000, "yaw")[:, 1, 0],
                     pair_rotations(np.random.default_rng(2), 20_000, "yaw")[:, 0, 0]) % (2 * np.pi)
    assert np.allclose(got, a)
    with pytest.raises(ConfigError, match="spin"):
        pair_rotations(rng, 1, "spin")


def test_rotate_pairs_turns_each_pair_rigidly_and_together():
    rng = np.random.default_rng(3)
    clouds = [torch.as_tensor(rng.normal(size=(4, n, 3)), dtype=torch.float32) for n in (5, 6, 7)]
    rot = pair_rotations(rng, 4, "rotation")
    out = rotate_pairs(clouds, rot)
    for b in range(4):  # pair b: every point of its three clouds by the same rotation
        for x, y in zip(clouds, out, strict=True):
            assert np.allclose(y[b].numpy(), x[b].numpy() @ rot[b].T, atol=1e-5)
    # distances between the gripper, hand and object points (what the labels read) are kept
    d0 = torch.cdist(clouds[0], clouds[1])
    assert torch.allclose(torch.cdist(out[0], out[1]), d0, atol=1e-5)


def test_predict_pairs_turned_scores_each_pair_in_a_random_frame():
    class Score(torch.nn.Module):  # a frame-free score (centroid distance) and a frame-bound one
        def __init__(self, frame_free: bool):
            super().__init__()
            self.frame_free = frame_free

        def forward(self, g, h, o):
            if self.frame_free:
                return (g.mean(1) - h.mean(1)).norm(dim=1)
            return g.mean(1)[:, 2] * 10

    loader = torch.utils.data.DataLoader(_data(40, 0), batch_size=16, collate_fn=collate_pairs)
    for frame_free in (True, False):
        p0, y0 = predict_pairs(Score(frame_free), loader)
        p1, y1 = predict_pairs(Score(frame_free), loader, turn=np.random.default_rng(0))
        assert np.array_equal(y0, y1) and len(p0) == 40
        assert np.allclose(p0, p1, atol=1e-5) == frame_free


def test_augmented_training_is_seeded_resumes_and_differs_from_plain(tmp_path):
    tr, va = _data(48, 0), _data(16, 1)
    plain = TrainSettings(epochs=2, batch_size=16, net=TINY, **PTS)
    aug2 = TrainSettings(epochs=2, batch_size=16, net=TINY, augment="rotation", **PTS)
    aug1 = TrainSettings(epochs=1, batch_size=16, net=TINY, augment="rotation", **PTS)
    p = train(tr, va, plain, tmp_path / "plain")
    a = train(tr, va, aug2, tmp_path / "a")
    b = train(tr, va, aug2, tmp_path / "b")
    train(tr, va, aug1, tmp_path / "c")
    c = train(tr, va, aug2, tmp_path / "c", resume=True)
    wp, wa, wb, wc = (_weights(r.last_checkpoint) for r in (p, a, b, c))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)  # the same rotations for the same seed
    assert all(torch.equal(wa[k], wc[k]) for k in wa)  # resume turns the pairs as before
    assert not all(torch.equal(wa[k], wp[k]) for k in wa)  # the pairs were turned
    assert load_checkpoint(a.last_checkpoint)["settings"]["augment"] == "rotation"
    with pytest.raises(ConfigError, match="augment"):  # a plain run cannot resume augmented
        train(tr, va, aug2, tmp_path / "plain", resume=True)
    with pytest.raises(ConfigError, match="augment"):
        TrainSettings(augment="spin")


def test_settings_of_a_resumed_run_must_match(tmp_path):
    cfg = TrainSettings(epochs=1, batch_size=16, net=TINY, **PTS)
    with pytest.raises(DataError, match="not found"):
        train(_data(16, 0), None, cfg, tmp_path / "x", resume=True)
    train(_data(16, 0), None, cfg, tmp_path / "x")
    with pytest.raises(ConfigError, match="already holds"):
        train(_data(16, 0), None, cfg, tmp_path / "x")
    other = TrainSettings(epochs=2, batch_size=8, net=TINY, **PTS)
    with pytest.raises(ConfigError, match="batch_size"):
        train(_data(16, 0), None, other, tmp_path / "x", resume=True)


def test_sampler_balance_and_settings_checks(tmp_path):
    cfg = TrainSettings(epochs=1, batch_size=16, balance="sampler", net=TINY, **PTS)
    res = train(_data(32, 0), None, cfg, tmp_path / "s")
    assert res.steps == 2
    with pytest.raises(ConfigError) as e:
        TrainSettings(balance="x", epochs=0, val_fraction=1.5)
    assert "balance" in str(e.value) and "epochs" in str(e.value) and "val_fraction" in str(e.value)
    assert TrainSettings.from_dict(cfg.as_dict()) == cfg


def _index(n_objects: int = 10, pairs: int = 6):
    from cograsp.labelers.reader import COLUMNS, PairIndex, Source

    obj = np.repeat(np.arange(n_objects), pairs)
    cols = {c: np.zeros(len(obj), dt) for c, dt in COLUMNS.items()}
    cols["object"] = obj
    cols["robot_index"] = np.tile(np.arange(pairs), n_objects)
    # two sources hold the same object ids: a held-out id must leave both
    cols["source"] = (obj >= n_objects // 2).astype(np.int32)
    ids = [f"builtin/o-{k % (n_objects // 2)}" for k in range(n_objects)]
    src = [Source(Path("/a"), "run"), Source(Path("/b"), "run")]
    return PairIndex(src, ids, (np.arange(n_objects) >= n_objects // 2).astype(np.int32),
                     -np.ones(n_objects, np.int32), cols)  # fmt: skip


def test_object_split_leaves_no_object_on_both_sides():
    from cograsp.labelers.reader import split_by_object, split_by_pair

    index = _index()
    for seed in range(5):
        tr, va = split_by_object(index, 0.2, rng=np.random.default_rng(seed))
        a, b = set(tr.row_object_ids()), set(va.row_object_ids())
        assert a and b and not (a & b)
        assert len(tr) + len(va) == len(index)
    tr, va = split_by_pair(index, 0.2, rng=np.random.default_rng(0))
    assert len(va) == round(0.2 * len(index)) and len(tr) + len(va) == len(index)


@pytest.mark.timeout(300)
def test_ddp_two_processes_match_one_process_with_twice_the_batch(tmp_path):
    """torchrun, 2 CPU processes (gloo), batch 8 each == 1 process, batch 16."""
    settings = {"epochs": 1, "batch_size": 8, "seed": 4, "grad_clip": 0.0,
                "net": TINY.as_dict()}  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
           "--nproc_per_node", "2", "-m", "cograsp.training.train", "--ddp", "--synthetic", "32",
           "--out", str(tmp_path / "ddp"), "--settings", json.dumps(settings), "--quiet"]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ddp = load_checkpoint(tmp_path / "ddp/checkpoints/last.pt")
    assert ddp["epoch"] == 0 and ddp["metrics"]["history"][0]["steps"] == 2
    single_cfg = TrainSettings.from_dict({**settings, "batch_size": 16})
    full = SyntheticPairs(32, seed=4)
    res = train(full, None, single_cfg, tmp_path / "one")
    one = _weights(res.last_checkpoint)
    for k in one:
        assert torch.allclose(one[k], ddp["model"][k], atol=1e-5, rtol=1e-4), k
    # and training moved the weights (the comparison is not between two initialisations)
    init = TrainSettings.from_dict(settings)
    from cograsp.training.pointnet import PruningNet

    w0 = PruningNet(init.net, generator=torch.Generator().manual_seed(4)).state_dict()
    assert any(not torch.allclose(w0[k], one[k]) for k in one)
