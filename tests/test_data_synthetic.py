"""SyntheticScenes: exact geometry, consistent labels, determinism; augmentation keeps labels consistent."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from twins_rt.data import (
    AsymmetricOcclusion,
    ColorJitter,
    RandomCrop,
    SyntheticScenes,
    WeakStrongViews,
    collate,
    train_transform,
)
from twins_rt.data.synthetic import SYNTHETIC_THING_CLASSES


def _warp(source: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Bilinear sample of ``source`` (3,H,W) at ``p + flow`` for every target pixel p."""
    _, h, w = source.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    gx = 2 * (xs + flow[0].double()) / (w - 1) - 1
    gy = 2 * (ys + flow[1].double()) / (h - 1) - 1
    grid = torch.stack([gx, gy], -1)[None].float()
    return F.grid_sample(source[None], grid, align_corners=True, mode="bilinear", padding_mode="zeros")[0]


def _flow_of(s: dict) -> torch.Tensor:
    if "flow" in s:
        return s["flow"]
    return torch.cat([-s["disparity"], torch.zeros_like(s["disparity"])])


@pytest.mark.parametrize("task", ["stereo", "flow"])
def test_integer_shifts_are_exact(task):
    ds = SyntheticScenes(3, size=(64, 96), task=task, subpixel=False, seed=5)
    for i in range(3):
        s = ds[i]
        f = _flow_of(s)
        assert torch.equal(f, f.round())
        err = (_warp(s["source"], f) - s["target"]).abs().amax(0)
        inside = ((torch.arange(96) + f[0]) >= 0) & ((torch.arange(96) + f[0]) <= 95)
        inside &= ((torch.arange(64)[:, None] + f[1]) >= 0) & ((torch.arange(64)[:, None] + f[1]) <= 63)
        exact = (err[inside] < 1e-5).float().mean()
        assert exact > 0.85, exact  # the rest are occluded in the source


def test_subpixel_geometry_is_consistent():
    ds = SyntheticScenes(2, size=(64, 96), task="stereo", seed=1, max_disparity=12.3)
    s = ds[0]
    f = _flow_of(s)
    assert (f[0] != f[0].round()).any()
    good = (_warp(s["source"], f) - s["target"]).abs().amax(0).median()
    off = (_warp(s["source"], f + torch.tensor([0.5, 0.0])[:, None, None]) - s["target"]).abs().amax(0).median()
    assert good < 0.5 * off
    assert s["disparity"].min() >= 0 and s["valid"].all()


def test_labels_and_determinism():
    ds = SyntheticScenes(4, size=(64, 128), task="flow", seed=3, num_objects=(4, 6))
    a, b = ds[2], ds[2]
    for k in ("target", "source", "flow", "semantic"):
        assert torch.equal(a[k], b[k])
    assert not torch.equal(a["target"], SyntheticScenes(4, size=(64, 128), task="flow", seed=4)[2]["target"])
    sem = a["semantic"]
    assert sem.dtype == torch.int64 and 0 <= sem.min() and sem.max() < ds.num_classes
    inst = a["instances"]
    assert inst["masks"].dtype == torch.bool and inst["masks"].shape[1:] == sem.shape
    assert (inst["masks"].sum(0) <= 1).all()  # disjoint
    for m, lab in zip(inst["masks"], inst["labels"]):
        assert int(lab) in SYNTHETIC_THING_CLASSES and (sem[m] == lab).all() and m.any()
    # rigid objects move as one: the flow is constant on each instance
    for m in inst["masks"]:
        assert a["flow"][:, m].std(dim=1).max() < 1e-6
    unl = SyntheticScenes(1, size=(32, 32), geometry_labels=False)[0]
    assert not unl["valid"].any() and "semantic" in unl


def test_synthetic_checks():
    with pytest.raises(ValueError, match="task"):
        SyntheticScenes(1, task="depth")
    with pytest.raises(ValueError, match="size"):
        SyntheticScenes(1, size=(4, 4))
    with pytest.raises(IndexError):
        SyntheticScenes(1)[1]


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_crop_keeps_labels_aligned():
    s = SyntheticScenes(1, size=(64, 128), seed=2, num_objects=(5, 6))[0]
    c = RandomCrop((32, 48))(s, _gen(0))
    assert c["target"].shape == (3, 32, 48) and c["semantic"].shape == (32, 48) and c["valid"].shape == (1, 32, 48)
    # locate the crop and compare every key
    found = [(y, x) for y in range(33) for x in range(81) if torch.equal(s["target"][:, y : y + 32, x : x + 48], c["target"])]
    assert found
    y, x = found[0]
    for k in ("source", "disparity", "valid", "semantic"):
        assert torch.equal(s[k][..., y : y + 32, x : x + 48], c[k])
    assert all(m.any() for m in c["instances"]["masks"])
    with pytest.raises(ValueError, match="RandomCrop.size"):
        RandomCrop((65, 10))(s, _gen(0))


def test_photometric_augmentations():
    s = SyntheticScenes(1, size=(32, 64), seed=2)[0]
    j1, j2 = ColorJitter(asymmetric_prob=0.0)(s, _gen(1)), ColorJitter(asymmetric_prob=0.0)(s, _gen(1))
    assert torch.equal(j1["target"], j2["target"]) and not torch.equal(j1["target"], s["target"])
    assert j1["target"].min() >= 0 and j1["target"].max() <= 1
    assert torch.equal(j1["disparity"], s["disparity"]) and torch.equal(j1["semantic"], s["semantic"])
    o = AsymmetricOcclusion(prob=1.0, size=(5, 10))(s, _gen(0))
    assert torch.equal(o["target"], s["target"]) and not torch.equal(o["source"], s["source"])
    assert torch.equal(o["disparity"], s["disparity"])
    t = train_transform((16, 32))(s, _gen(3))
    assert t["target"].shape == (3, 16, 32)


def test_weak_strong_views_share_geometry():
    s = SyntheticScenes(1, size=(64, 96), seed=7)[0]
    weak, strong = WeakStrongViews(crop_size=(32, 64))(s, _gen(11))
    for k in ("disparity", "valid", "semantic"):
        assert torch.equal(weak[k], strong[k])
    assert weak["target"].shape == (3, 32, 64) and not torch.equal(weak["target"], strong["target"])
    batch = collate([weak, strong])
    assert batch["target"].shape == (2, 3, 32, 64) and len(batch["instances"]) == 2 and len(batch["meta"]) == 2


def test_textures_are_rendered_only_where_the_layer_is():
    """The renderer evaluates a layer's texture on its own pixels only: the values equal the
    texture of the whole grid at those pixels, bit for bit."""
    import numpy as np

    ds = SyntheticScenes(2, size=(40, 72), seed=3)
    h, w = ds.size
    ys, xs = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    for layer in ds._layers(1):
        m = layer.inside(xs, ys)
        np.testing.assert_array_equal(layer.texture(xs[m], ys[m]), layer.texture(xs, ys)[:, m])
