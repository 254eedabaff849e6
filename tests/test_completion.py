"""Shape completion: kernels against their references, frames and normalisation, the net's
shapes, bad input, a tiny overfit that beats the partial cloud, and the complete stage's CLI."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cograsp.datagen.camera import look_at
from cograsp.datagen.completion import (
    SCALE_M,
    CompletionNet,
    chamfer_l1,
    chamfer_l1_ref,
    complete_partial,
    completion_metrics,
    completion_metrics_ref,
    denormalise,
    estimate_normals,
    face_camera,
    load_completion_net,
    mirror_completion,
    normalise,
    transform,
    view_normals,
    world_from_view,
)
from cograsp.errors import DataError
from cograsp.training.completion import Sample, TrainSettings, train_completion_net

TINY_NET = {"n_coarse": 32, "fold": 4, "enc1": (16, 32), "enc2": (32, 64), "coarse_hidden": (64,),
            "fold_hidden": (32, 16)}


def test_chamfer_kernel_equals_the_brute_force_reference_and_its_gradient():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(3, 40, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.rand(3, 25, 3, generator=g, dtype=torch.float64)
    fast = chamfer_l1(a, b)
    assert torch.allclose(fast, chamfer_l1_ref(a.detach(), b), atol=1e-12)
    # the gathered-pairs gradient equals the gradient through the full distance matrix
    fast.sum().backward()
    grad_fast = a.grad.clone()
    a.grad = None
    d = torch.cdist(a, b)
    (0.5 * (d.min(2).values.mean(1) + d.min(1).values.mean(1))).sum().backward()
    assert torch.allclose(grad_fast, a.grad, atol=1e-10)


def test_completion_metrics_equal_the_reference_and_score_a_perfect_cloud_perfectly():
    rng = np.random.default_rng(1)
    pred, truth = rng.random((200, 3)) * 0.1, rng.random((300, 3)) * 0.1
    assert completion_metrics(pred, truth) == pytest.approx(completion_metrics_ref(pred, truth))
    same = completion_metrics(truth, truth)
    assert same.chamfer_l1_mm == 0 and same.f_score == 1.0
    far = completion_metrics(truth + 0.5, truth)  # 50 cm off: nothing within 1 cm
    assert far.f_score == 0.0 and far.chamfer_l1_mm > 10


def test_normalisation_round_trips_and_keeps_true_size():
    rng = np.random.default_rng(2)
    small, big = rng.random((50, 3)) * 0.02 + 0.3, rng.random((50, 3)) * 0.2 - 1.0
    for p in (small, big):
        x, centre = normalise(p)
        assert np.allclose(centre, p.mean(0)) and np.allclose(x.mean(0), 0, atol=1e-6)
        assert np.allclose(denormalise(x, centre), p, atol=1e-6)
    # a constant scale: the normalised spread keeps the 10x ratio of the true sizes
    ratio = normalise(big)[0].std(axis=0) / normalise(small)[0].std(axis=0)
    assert ratio == pytest.approx(big.std(axis=0) / small.std(axis=0), rel=1e-4)
    assert normalise(big)[0].std(axis=0) == pytest.approx(big.std(axis=0) / SCALE_M, rel=1e-4)


def test_view_frame_is_gravity_aligned_and_faces_along_the_camera():
    for eye in [(0.5, 0.2, 0.4), (-0.3, -0.6, 0.1), (1e-9, 0.0, 0.8)]:  # last: looking straight down
        cam = look_at(np.array(eye), np.zeros(3))
        v = world_from_view(cam)
        r = v[:3, :3]
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-9) and np.linalg.det(r) == pytest.approx(1.0)
        assert np.allclose(r[:, 2], [0, 0, 1])  # view z = world up
        horizontal = cam[:3, 2] - np.array([0, 0, cam[2, 2]])
        if np.linalg.norm(horizontal) > 1e-6:  # view x = the optical axis' horizontal part
            assert np.allclose(r[:, 0], horizontal / np.linalg.norm(horizontal))


def test_mirror_reflects_across_the_vertical_plane_through_the_centroid():
    rng = np.random.default_rng(3)
    p = rng.random((30, 3))
    out = mirror_completion(p)
    assert out.shape == (60, 3) and np.allclose(out[:30], p)
    assert np.allclose(out[30:, 1:], p[:, 1:])  # vertical plane facing the camera: y, z kept
    assert np.allclose(out[30:, 0] + p[:, 0], 2 * p[:, 0].mean())


def test_pca_normals_point_outward_on_a_sphere_and_towards_the_camera_on_a_plane():
    rng = np.random.default_rng(4)
    d = rng.normal(size=(500, 3))
    sphere = 0.05 * d / np.linalg.norm(d, axis=1, keepdims=True) + [0.1, 0.2, 0.3]
    n = estimate_normals(sphere)
    radial = (sphere - [0.1, 0.2, 0.3]) / 0.05
    assert np.allclose(np.linalg.norm(n, axis=1), 1) and (np.einsum("ni,ni->n", n, radial) > 0.95).all()
    plane = np.c_[rng.random((200, 2)), np.zeros(200)]
    assert (estimate_normals(plane, toward=np.array([0.5, 0.5, -1.0]))[:, 2] < -0.99).all()


def test_net_output_shapes_and_input_order_does_not_matter():
    net = CompletionNet(**TINY_NET).eval()
    x = torch.randn(2, 50, 3)
    coarse, fine = net(x)
    assert coarse.shape == (2, 32, 3) and fine.shape == (2, 128, 3) and net.n_output == 128
    coarse_p, fine_p = net(x[:, torch.randperm(50)])
    assert torch.allclose(fine, fine_p, atol=1e-5) and torch.allclose(coarse, coarse_p, atol=1e-5)


def _sphere_views(n_views: int, rng: np.random.Generator, centre=(0.0, 0.0, 0.05), radius=0.05):
    """Caps of a sphere on the table facing cameras around it (object frame = world)."""
    d = rng.normal(size=(4000, 3))
    surface = radius * d / np.linalg.norm(d, axis=1, keepdims=True) + centre
    samples = []
    for k in range(n_views):
        az = 2 * np.pi * k / n_views
        eye = np.array([0.5 * np.cos(az), 0.5 * np.sin(az), 0.3])
        axis = (eye - centre) / np.linalg.norm(eye - centre)
        seen = surface[(surface - centre) @ axis > 0.5 * radius]  # a cap: a quarter of the sphere
        samples.append(Sample("synthetic/sphere", seen.astype(np.float32), np.eye(4),
                              look_at(eye, np.asarray(centre)), "view"))
    return samples, surface.astype(np.float32)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    rng = np.random.default_rng(5)
    samples, surface = _sphere_views(8, rng)
    out = tmp_path_factory.mktemp("completion") / "net.pt"
    settings = TrainSettings(epochs=30, batch=8, lr=1e-2, n_input=32, n_target=128, n_coarse_target=32,
                             max_minutes=1.0, threads=1, net=TINY_NET)
    doc = train_completion_net(samples, samples[:2], {"synthetic/sphere": surface}, out, settings)
    return out, doc, samples, surface


def test_a_tiny_overfit_net_completes_better_than_the_partial_cloud(tiny_checkpoint):
    out, doc, samples, surface = tiny_checkpoint
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["best_epoch"] >= 1 and meta["recipe"]["net"]["n_coarse"] == 32
    assert meta["val_chamfer_l1_mm"] < meta["curve"][0]["val_chamfer_l1_mm"]
    net = load_completion_net(out)
    smp = samples[3]
    scores = {}
    for method in ("partial", "learned", "learned+view"):
        pts, normals = complete_partial(method.split("+")[0], smp.points_in_object, smp.world_from_object,
                                        smp.world_from_camera, 128, np.random.default_rng(0),
                                        object_id="synthetic/sphere", net=net,
                                        merge_view=method.endswith("+view"))
        assert pts.shape == normals.shape == (128, 3) and pts.dtype == np.float32
        assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)
        scores[method] = completion_metrics(pts, surface)
    for method in ("learned", "learned+view"):
        assert scores[method].chamfer_l1_mm < 0.7 * scores["partial"].chamfer_l1_mm
        assert scores[method].recall > scores["partial"].recall


def test_completion_outputs_are_in_the_object_frame():
    """A posed object: every method's cloud comes back in the object frame (near the truth)."""
    rng = np.random.default_rng(6)
    samples, surface = _sphere_views(1, rng)
    world_from_object = np.eye(4)
    world_from_object[:3, 3] = [0.2, -0.1, 0.0]
    world_from_object[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    seen_world = samples[0].points_in_object
    seen_obj = transform(np.linalg.inv(world_from_object), seen_world)
    truth_obj = transform(np.linalg.inv(world_from_object), surface)
    # the partial's points are the seen ones: all on the surface after the frame round trip;
    # the symmetry's are half seen, half mirrored off the sphere (a cap's centroid is near it)
    for method, share in (("partial", 0.99), ("symmetry", 0.45)):
        pts, _ = complete_partial(method, seen_obj, world_from_object, samples[0].world_from_camera, 256,
                                  np.random.default_rng(0), object_id="synthetic/sphere")
        assert completion_metrics(pts, truth_obj, threshold=0.002).precision > share


@pytest.mark.parametrize("bad", ["empty", "nan"])
def test_bad_partial_clouds_raise_an_error_naming_the_object(bad):
    pts = np.zeros((0, 3)) if bad == "empty" else np.array([[0.0, 0.0, np.nan], [0.1, 0.0, 0.0]])
    with pytest.raises(DataError, match=r"builtin/mug-7 \(view 2\).*(empty|NaN)"):
        complete_partial("partial", pts, np.eye(4), look_at(np.array([0.5, 0, 0.3]), np.zeros(3)), 64,
                         np.random.default_rng(0), object_id="builtin/mug-7 (view 2)")


def test_only_the_view_based_methods_make_the_complete_stage_read_views():
    from cograsp.config import build_config
    from cograsp.stages import upstream

    assert upstream(["complete"], build_config(preset="tiny")) == ["objects", "complete"]
    for method in ("partial", "symmetry", "learned"):
        cfg = build_config(preset="tiny", sets=[f"complete.method={method}"])
        assert upstream(["complete"], cfg) == ["objects", "render", "complete"]


@pytest.mark.slow  # renders an object and runs three commands: ~20 s on 2 busy cores
def test_complete_command_learned_and_partial_from_a_rendered_view(tmp_path, tiny_checkpoint):
    from cograsp.cli import app

    out, *_ = tiny_checkpoint
    run = tmp_path / "run"
    runner = CliRunner()
    for method in ("partial", "learned"):
        res = runner.invoke(app, ["complete", "--run", str(run), "--objects", "builtin/box-0", "--preset",
                                  "tiny", "--executor", "serial", "--method", method, "--model", str(out),
                                  "--view", "1"])
        assert res.exit_code == 0, res.output
        with h5py.File(run / "objects" / "builtin" / "box-0" / "completion.h5") as f:
            assert f["points"].shape == f["normals"].shape == (512, 3)
            recorded = "learned+view" if method == "learned" else method  # complete.merge_view on
            assert f.attrs["method"] == recorded and f.attrs["view"] == 1 and f.attrs["normals"] == "pca"
            assert (f.attrs["model_sha256"] != "") == (method == "learned")
    assert (run / "objects" / "builtin" / "box-0" / "views.h5").is_file()
    res = runner.invoke(app, ["complete", "--run", str(run), "--objects", "builtin/box-0", "--preset", "tiny",
                              "--executor", "serial", "--method", "partial", "--view", "5"])
    assert res.exit_code == 1 and "builtin/box-0: complete.view = 5, but views.h5 has 2 views" in res.output


def test_seen_normals_face_the_camera_inside_a_bowl():
    """The inside of a bowl seen from above: the centroid rule points its normals down (away
    from the centroid above them); face_camera turns the seen ones up, towards the camera."""
    rng = np.random.default_rng(0)

    def bowl(n):  # the lower hemisphere's band, radius 5 cm, uniform in area
        u, w = rng.uniform(0, 2 * np.pi, n), rng.uniform(0.2, 1.0, n)
        return 0.05 * np.stack([np.sqrt(1 - w**2) * np.cos(u), np.sqrt(1 - w**2) * np.sin(u), -w], 1)

    inner, seen = bowl(1500), bowl(6000)  # the completed cloud and the view's denser points
    true = -inner / np.linalg.norm(inner, axis=1, keepdims=True)  # into the bowl: up and inwards
    camera = np.array([0.0, 0.0, 0.4])
    naive = estimate_normals(inner)
    fixed = face_camera(inner, naive, seen, camera)
    assert np.mean(np.einsum("ij,ij->i", naive, true) > 0) < 0.2
    assert np.mean(np.einsum("ij,ij->i", fixed, true) > 0) > 0.95
    far = face_camera(inner, naive, seen + [0.0, 0.0, 1.0], camera)  # nothing seen nearby
    np.testing.assert_array_equal(far, naive)


def test_view_normals_take_the_cameras_normal_on_the_seen_surface():
    """A plane the camera saw (z = 0, normal +z) and a completed cloud of it whose points lie
    1.5 mm about it (at most 2), as a net's do: the normals fitted to the completed cloud are
    blurred, the view's own are exact (every such point is within 3 mm of the view's 1 mm grid);
    points beyond 3 mm of the view (an unseen underside) keep theirs."""
    rng = np.random.default_rng(1)
    grid = np.linspace(-0.05, 0.05, 101)
    seen = np.c_[np.stack(np.meshgrid(grid, grid), -1).reshape(-1, 2), np.zeros(101 * 101)]
    near = np.c_[rng.uniform(-0.05, 0.05, (800, 2)), np.clip(rng.normal(0, 0.0015, 800), -0.002, 0.002)]
    under = np.c_[rng.uniform(-0.05, 0.05, (100, 2)), np.full(100, -0.02)]
    pts, camera = np.concatenate([near, under]), np.array([0.0, 0.0, 0.5])
    fitted = face_camera(pts, estimate_normals(pts), seen, camera)
    fixed = view_normals(pts, fitted, seen, camera)

    def error_deg(n):
        return np.degrees(np.arccos(np.clip(n[:, 2], -1, 1)))

    assert np.median(error_deg(fitted[:800])) > 4
    assert error_deg(fixed[:800]).max() < 1e-6
    np.testing.assert_array_equal(fixed[800:], fitted[800:])


def test_view_normals_option_keeps_existing_hashes_and_marks_the_stages_that_read_it():
    """complete.view_normals is left out of the section digest (opt(digest=False)): turning it on
    changes the hash of a learned complete stage and of check-scenes through their fingerprints,
    not that of an oracle completion (which never reads it) nor of any other stage."""
    from cograsp.config import build_config
    from cograsp.stages import STAGES, config_hash, load_stages

    load_stages()
    for method, changes in (("oracle", False), ("learned", True), ("symmetry", True), ("partial", False)):
        off = build_config(preset="tiny", sets=[f"complete.method={method}"])
        on = build_config(preset="tiny", sets=[f"complete.method={method}", "complete.view_normals=true"])
        assert off.hash_of("complete") == on.hash_of("complete")
        assert (config_hash(off, STAGES["complete"]) != config_hash(on, STAGES["complete"])) == changes
        assert config_hash(off, STAGES["check-scenes"]) != config_hash(on, STAGES["check-scenes"])
        assert config_hash(off, STAGES["robot-grasps"]) == config_hash(on, STAGES["robot-grasps"])
    assert "view_normals" in json.loads(on.section_json("complete"))  # still recorded in the files
