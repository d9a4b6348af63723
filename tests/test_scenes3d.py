"""FlyingShapes (twins_rt.data.scenes3d): exact geometry, occlusion mask, range, labels, determinism, flow, format."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from twins_rt.data.registry import DataConfig, build_dataset
from twins_rt.data.scenes3d import (FLYING_SHAPES_THING_CLASSES, Camera, FlyingShapes, Scene, Surface, cast, shade,
                                    _SKIMAGE_PHOTOS)

H, W = 24, 48


def _grid() -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.divmod(np.arange(H * W), W)
    return xs.astype(np.float64), ys.astype(np.float64)


def _cams(fx: float = 50.0) -> tuple[Camera, Camera]:
    return Camera(fx, fx, (W - 1) / 2, (H - 1) / 2), Camera(fx, fx, (W - 1) / 2, (H - 1) / 2, x0=1.0)


def _plane_scene(ds: FlyingShapes, axes: np.ndarray, z: float, *, extra: list[Surface] = ()) -> Scene:
    rng = np.random.default_rng(7)
    surfaces = [Surface("patch", 0, np.array([0.0, 0.0, z]), axes, np.ones(2), "infinite"), *extra]
    objects = [ds._look(rng, 0, 0, z * 0.3)] + [ds._look(rng, 2, 0, 0.5 * z) for _ in extra]
    return Scene(surfaces, objects, np.array([0.0, 0.0, -1.0]), 0.5)


def _view(scene: Scene, cam: Camera, xs: np.ndarray, ys: np.ndarray, *, grid: bool = False) -> np.ndarray:
    hits = cast(scene, cam, xs, ys, grid=(H, W) if grid else None)
    return shade(scene, hits)


def test_fronto_parallel_plane_integer_disparity_matches_pixel_for_pixel():
    ds = FlyingShapes(1, size=(H, W), photometric=False)
    cam_l, cam_r = _cams()
    d = 6  # Z = fx * B / d with B = 1
    scene = _plane_scene(ds, np.eye(3), cam_l.fx / d)
    xs, ys = _grid()
    left = _view(scene, cam_l, xs, ys, grid=True).reshape(H, W, 3)
    right = _view(scene, cam_r, xs, ys, grid=True).reshape(H, W, 3)
    r = ds.render_scene(scene, cam_l, cam_r)
    np.testing.assert_allclose(r["geometry"][0], d, rtol=1e-12)
    # left pixel x shows what right pixel x - d shows (same surface point, same texture value)
    np.testing.assert_allclose(left[:, d:], right[:, :-d], atol=1e-5)
    assert np.abs(left[:, d:] - left[:, :-d]).max() > 0.05  # the texture is not flat: the check has teeth
    assert not r["visible"][:, :d].any() and r["visible"][:, d + 1:].all()  # out of the right frame: invalid


def test_slanted_plane_left_x_maps_to_right_x_minus_d():
    ds = FlyingShapes(1, size=(H, W), photometric=False)
    cam_l, cam_r = _cams()
    a = math.radians(50)  # turned about the y axis: depth (and disparity) changes along x
    rot = np.array([[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]])
    scene = _plane_scene(ds, rot, cam_l.fx / 8.0)
    r = ds.render_scene(scene, cam_l, cam_r)
    d = r["geometry"][0]
    assert d.max() - d.min() > 3.0  # really slanted
    xs, ys = _grid()
    z = r["depth"].ravel()
    np.testing.assert_allclose(d.ravel(), cam_l.fx / z, rtol=1e-12)
    left = r["target"].reshape(-1, 3)
    right_at = _view(scene, cam_r, xs - d.ravel(), ys)  # the right view, ray-cast at the sub-pixel match
    ok = r["visible"].ravel()
    assert ok.mean() > 0.5
    np.testing.assert_allclose(right_at[ok], left[ok], atol=1e-5)
    wrong = _view(scene, cam_r, xs - d.ravel() + 1.5, ys)  # 1.5 px off: a different texture value
    assert np.abs(wrong[ok] - left[ok]).max() > 0.05


def test_valid_is_false_exactly_where_the_right_view_is_occluded():
    ds = FlyingShapes(1, size=(H, W), photometric=False)
    cam_l, cam_r = _cams()
    fx = cam_l.fx
    z_near = fx / 10.0  # a fronto-parallel card at d = 10 covering left columns 19-28
    card = Surface("patch", 1, np.array([0.0, 0.0, z_near]), np.eye(3), np.array([5.25 * z_near / fx, 1e3]), "rect")
    scene = _plane_scene(ds, np.eye(3), fx / 2.0, extra=[card])  # background at d = 2
    r = ds.render_scene(scene, cam_l, cam_r)
    d, vis = r["geometry"][0], r["visible"]
    cols = np.arange(W)
    on_card = np.abs(cols - (W - 1) / 2) <= 5.25
    np.testing.assert_allclose(d[:, on_card], 10.0, rtol=1e-12)
    np.testing.assert_allclose(d[:, ~on_card], 2.0, rtol=1e-12)
    # right view: the card at left columns - 10; a background pixel x (seen at x - 2) is hidden behind it
    # when x - 2 lies in the card's right-view span (columns 9-18), i.e. x in 11-18: 8 columns left of the card
    hidden = ~on_card & (np.abs(cols - 2 - ((W - 1) / 2 - 10)) <= 5.25)
    assert hidden.sum() == 8
    out = cols - d[0] < -0.5
    assert not vis[:, hidden].any()
    assert vis[:, ~hidden & ~out].all()
    assert not vis[:, out].any()


def test_samples_are_exact_at_visible_pixels_and_reach_the_disparity_range():
    ds = FlyingShapes(4, size=(32, 64), photometric=False, num_objects=(5, 12), seed=3)
    xs, ys = np.divmod(np.arange(32 * 64), 64)[::-1]
    tops, bottoms = [], []
    for i in range(len(ds)):
        r = ds.render(i)
        cam_l, cam_r = r["cameras"]
        d = r["geometry"][0].ravel()
        ok = r["visible"].ravel()
        right_at = shade(r["scene"], cast(r["scene"], cam_r, xs - d, ys.astype(np.float64)))
        np.testing.assert_allclose(right_at[ok], r["target"].reshape(-1, 3)[ok], atol=1e-5)
        assert 0.3 < ok.mean() < 1.0  # occlusions exist, most pixels are matched
        tops.append(d[ok].max())
        bottoms.append(d.min())
    assert min(tops) >= 0.85 * ds.dmax  # every sample reaches the top of the range (192 px at 640 wide)
    assert max(tops) <= 1.2 * ds.dmax
    assert min(bottoms) < 1.0  # and the far background is near 0 px
    assert math.isclose(ds.dmax, 192.0 * 64 / 640)


def test_labels_are_consistent_with_the_objects():
    ds = FlyingShapes(3, size=(32, 64), num_objects=(8, 15), seed=5)
    for i in range(len(ds)):
        s = ds[i]
        sem, inst = s["semantic"], s["instances"]
        assert sem.dtype == torch.int64 and set(sem.unique().tolist()) <= set(range(ds.num_classes))
        masks, labels = inst["masks"], inst["labels"]
        assert masks.shape[0] == labels.shape[0] >= 1
        assert masks.flatten(1).any(1).all()  # no empty instance
        assert (masks.sum(0) <= 1).all()  # instances do not overlap
        for m, lab in zip(masks, labels):
            assert int(lab) in FLYING_SHAPES_THING_CLASSES and (sem[m] == lab).all()
        things = torch.isin(sem, torch.tensor(FLYING_SHAPES_THING_CLASSES))
        assert torch.equal(masks.any(0), things)  # every thing pixel belongs to one instance


def test_deterministic_per_seed_and_index():
    a, b = FlyingShapes(5, size=(16, 32), seed=11), FlyingShapes(5, size=(16, 32), seed=11)
    x, y = a[3], b[3]
    for k in ("target", "source", "disparity", "valid", "semantic"):
        assert torch.equal(x[k], y[k]), k
    assert torch.equal(a[3]["target"], x["target"])  # and again from the same object
    assert not torch.equal(a[2]["target"], x["target"])
    assert not torch.equal(FlyingShapes(5, size=(16, 32), seed=12)[3]["target"], x["target"])


def test_flow_truth_follows_the_moved_scene():
    ds = FlyingShapes(3, size=(32, 64), task="flow", photometric=False, num_objects=(5, 10), seed=2)
    ys, xs = np.divmod(np.arange(32 * 64), 64)
    for i in range(len(ds)):
        r = ds.render(i)
        scene, (cam_t, cam_s) = r["scene"], r["cameras"]
        flow = r["geometry"].reshape(2, -1)
        ok = r["visible"].ravel()
        moved = scene.moved()
        # a rotating object's Lambertian shading changes with its normal (as in a real scene): compare the
        # texture without the light (ambient 1), which moves with the surface exactly
        flat, flat_moved = (Scene(sc.surfaces, sc.objects, sc.light, 1.0) for sc in (scene, moved))
        tgt = shade(flat, cast(flat, cam_t, xs.astype(float), ys.astype(float), grid=(32, 64)))
        src_at = shade(flat_moved, cast(flat_moved, cam_s, xs + flow[0], ys + flow[1]))
        np.testing.assert_allclose(src_at[ok], tgt[ok], atol=1e-5)
        assert ok.mean() > 0.3 and np.abs(flow).max() > 1.0
        # the source image rendered on the grid is that moved scene
        np.testing.assert_allclose(shade(moved, cast(moved, cam_s, xs.astype(float), ys.astype(float), grid=(32, 64))),
                                   r["source"].reshape(-1, 3), atol=1e-6)
    s = ds[0]
    assert s["flow"].shape == (2, 32, 64) and "disparity" not in s


def test_sample_format_and_registry():
    ds = build_dataset(DataConfig(name="flyingshapes", options={"size": [16, 32], "num_samples": 3}))
    assert isinstance(ds, FlyingShapes) and len(ds) == 3
    s = ds[0]
    assert s["target"].shape == s["source"].shape == (3, 16, 32) and s["target"].dtype == torch.float32
    assert 0.0 <= float(s["target"].min()) and float(s["target"].max()) <= 1.0
    assert s["disparity"].shape == (1, 16, 32) and s["disparity"].dtype == torch.float32
    assert s["valid"].shape == (1, 16, 32) and s["valid"].dtype == torch.bool
    assert s["semantic"].shape == (16, 32) and "instances" not in s  # DataConfig.instances = False
    with_inst = build_dataset(DataConfig(name="flyingshapes", instances=True, options={"size": [16, 32]}))[0]
    assert with_inst["instances"]["masks"].dtype == torch.bool and with_inst["instances"]["labels"].dtype == torch.int64
    val = build_dataset(DataConfig(name="flyingshapes", split="val", options={"size": [16, 32]}))
    assert not torch.equal(val[0]["target"], s["target"])  # the split changes the seed
    photometric = FlyingShapes(1, size=(16, 32), seed=0)[0]
    clean = FlyingShapes(1, size=(16, 32), seed=0, photometric=False)[0]
    assert torch.equal(photometric["disparity"], clean["disparity"])
    assert not torch.allclose(photometric["target"], clean["target"], atol=1e-3)  # gain / gamma / noise applied
    unlabelled = FlyingShapes(1, size=(16, 32), geometry_labels=False)[0]
    assert not unlabelled["valid"].any() and not unlabelled["disparity"].any()
    with pytest.raises(ValueError, match="num_objects"):
        FlyingShapes(size=(16, 32), num_objects=(0, 3))
    with pytest.raises(IndexError, match="index"):
        ds[3]


def test_the_motorcycle_pair_is_never_a_texture():
    assert "stereo_motorcycle" not in _SKIMAGE_PHOTOS
    from twins_rt.data.scenes3d import photo_bank

    assert len(photo_bank()) >= 10


@pytest.mark.parametrize("name", ["flyingshapes_stereo", "flyingshapes_stereo_cpu", "synthetic_stereo_cpu"])
def test_shipped_recipes_load_and_differ_only_where_they_say(name):
    from pathlib import Path

    from twins_rt.train.config import TrainConfig

    folder = Path(__file__).resolve().parents[1] / "twins_rt/train/profiles"
    c = TrainConfig.from_toml(folder / f"{name}.toml")
    ds = build_dataset(c.data)
    assert tuple(ds.size) == c.crop and c.schedule == "onecycle" and c.lr == 2e-4 and c.mode == "supervised"
    if name == "synthetic_stereo_cpu":  # the control: the CPU recipe with other data
        cpu = TrainConfig.from_toml(folder / "flyingshapes_stereo_cpu.toml")
        same = {k: v for k, v in cpu.to_dict().items() if k not in ("data", "out_dir")}
        assert {k: v for k, v in c.to_dict().items() if k not in ("data", "out_dir")} == same
    else:
        assert isinstance(ds, FlyingShapes) and ds.valid_occluded
