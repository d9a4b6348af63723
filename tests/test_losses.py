"""Losses against hand-computed small cases."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from twins_rt.train.losses import (HungarianMatcher, SetCriterion, TwinsLoss, dice_loss, laplace_nll,
                                   semantic_to_targets, sequence_l1_loss, sequence_weights, sigmoid_ce_loss,
                                   uncertainty_kl, uncertainty_loss)


def test_sequence_weights():
    assert sequence_weights(3, 0.9) == pytest.approx([0.81, 0.9, 1.0])
    g = 0.9 ** (15 / 2)
    assert sequence_weights(3, 0.9, adjust_gamma=True) == pytest.approx([g * g, g, 1.0])


def test_sequence_l1_hand_computed():
    gt = torch.zeros(1, 1, 2, 2)
    valid = torch.tensor([[[True, True], [True, False]]])
    preds = []
    for e in (1.0, 2.0, 3.0):
        p = torch.full((1, 1, 2, 2), e)
        p[0, 0, 1, 1] = 100.0  # invalid pixel: ignored
        preds.append(p)
    loss = sequence_l1_loss(preds, gt, valid, gamma=0.9)
    assert float(loss) == pytest.approx(0.81 * 1 + 0.9 * 2 + 1.0 * 3)


def test_sequence_l1_flow_sums_channels_and_drops_huge_gt():
    gt = torch.zeros(1, 2, 1, 2)
    gt[0, :, 0, 1] = 800.0  # |gt| >= 700: invalid
    pred = torch.zeros(1, 2, 1, 2)
    pred[0, 0, 0, 0], pred[0, 1, 0, 0] = 1.0, -2.0
    assert float(sequence_l1_loss([pred], gt)) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="valid must be"):
        sequence_l1_loss([pred], gt, torch.ones(1, 3, 3, dtype=torch.bool))


def test_laplace_nll_value_and_gradient():
    gt = torch.zeros(1, 1, 1, 2)
    pred = torch.tensor([[[[1.0, 3.0]]]], requires_grad=True)
    sigma = torch.tensor([[[[2.0, 1.0]]]], requires_grad=True)
    nll = laplace_nll(sigma, pred, gt)
    expected = ((1 / 2 + math.log(2)) + (3 / 1 + 0.0)) / 2
    assert float(nll.detach()) == pytest.approx(expected)
    nll.backward()
    # d/dsigma (e/s + log s) = -e/s^2 + 1/s, averaged over 2 pixels
    assert sigma.grad.flatten().tolist() == pytest.approx([(-1 / 4 + 1 / 2) / 2, (-3 + 1) / 2])
    assert pred.grad is None  # the prediction is detached by default


def test_kl_zero_when_sigma_matches_errors_and_positive_otherwise():
    torch.manual_seed(0)
    gt = torch.zeros(1, 1, 8, 8)
    pred = torch.rand(1, 1, 8, 8) * 4
    same = uncertainty_kl(pred.abs().clone(), pred, gt)
    assert float(same) == pytest.approx(0.0, abs=1e-6)
    sigma = torch.full((1, 1, 8, 8), 0.1, requires_grad=True)
    kl = uncertainty_kl(sigma, pred, gt)
    assert float(kl.detach()) > 0.01
    kl.backward()
    assert sigma.grad.abs().sum() > 0
    parts = uncertainty_loss(sigma, pred, gt, kl_weight=0.5)
    assert float(parts["loss"].detach()) == pytest.approx(float(parts["nll"].detach()) + 0.5 * float(parts["kl"].detach()))


def test_semantic_to_targets_ignores_255():
    sem = torch.tensor([[[0, 0, 255], [2, 2, 7]]])
    (t,) = semantic_to_targets(sem, num_classes=3)
    assert t["labels"].tolist() == [0, 2]
    assert t["masks"].tolist() == [[[True, True, False], [False, False, False]],
                                   [[False, False, False], [True, True, False]]]


def _masks_logits(masks: torch.Tensor) -> torch.Tensor:
    return masks.float() * 20 - 10


def test_hungarian_matching_picks_the_right_assignment():
    h = w = 8
    t0 = torch.zeros(h, w, dtype=torch.bool)
    t0[:4] = True
    t1 = ~t0
    targets = [{"masks": torch.stack([t0, t1]), "labels": torch.tensor([1, 2])}]
    # query 2 predicts target 0, query 0 predicts target 1, query 1 is background
    logits = torch.full((1, 3, 4), -5.0)
    logits[0, 2, 1] = logits[0, 0, 2] = logits[0, 1, 3] = 5.0
    masks = torch.stack([_masks_logits(t1), torch.full((h, w), -10.0), _masks_logits(t0)])[None]
    (src, tgt), = HungarianMatcher(num_points=256)({"pred_logits": logits, "pred_masks": masks}, targets)
    assert dict(zip(src.tolist(), tgt.tolist())) == {2: 0, 0: 1}


def test_set_criterion_values():
    h = w = 8
    t0 = torch.zeros(h, w, dtype=torch.bool)
    t0[:, :4] = True
    targets = [{"masks": t0[None], "labels": torch.tensor([0])}]
    logits = torch.zeros(1, 2, 3)
    masks = torch.stack([_masks_logits(t0), torch.zeros(h, w)])[None]
    crit = SetCriterion(2, num_points=64)
    out = {"pred_logits": logits, "pred_masks": masks,
           "aux_outputs": [{"pred_logits": logits, "pred_masks": masks}]}
    losses = crit(out, targets)
    # uniform logits: CE = log 3 for every query, weights (1 for the matched, 0.1 for no-object)
    assert float(losses["loss_ce"]) == pytest.approx(math.log(3), rel=1e-5)
    # the matched mask is right: an inverted one costs far more (importance sampling puts 75 % of
    # the points on the boundary, where interpolated logits are ~0, so the right mask is not ~0)
    inverted = -_masks_logits(t0)[None, None].expand(1, 2, h, w)
    wrong = crit({"pred_logits": logits, "pred_masks": inverted}, targets)
    assert float(losses["loss_mask"]) < 0.5 * float(wrong["loss_mask"])
    assert float(losses["loss_dice"]) < 0.5 * float(wrong["loss_dice"])
    uniform = SetCriterion(2, num_points=4096, importance_sample_ratio=0.0)({"pred_logits": logits,
                                                                            "pred_masks": masks}, targets)
    assert float(uniform["loss_mask"]) < 0.4 and float(uniform["loss_dice"]) < 0.1  # only the edge band costs
    expected = sum(2.0 * losses[f"loss_ce{s}"] + 5.0 * losses[f"loss_mask{s}"] + 5.0 * losses[f"loss_dice{s}"]
                   for s in ("", "_0"))
    assert float(losses["loss"]) == pytest.approx(float(expected))
    assert set(losses) == {"loss_ce", "loss_mask", "loss_dice", "loss_ce_0", "loss_mask_0", "loss_dice_0", "loss"}
    # a (B, H, W) semantic map is converted; an empty image only pays the no-object CE
    empty = crit({"pred_logits": logits, "pred_masks": masks}, torch.full((1, h, w), 255))
    assert float(empty["loss_mask"]) == 0.0 and float(empty["loss_ce"]) == pytest.approx(math.log(3), rel=1e-5)


def test_point_losses_hand_computed():
    x = torch.tensor([[0.0, 0.0]])
    t = torch.tensor([[1.0, 0.0]])
    assert float(sigmoid_ce_loss(x, t, 1.0)) == pytest.approx(math.log(2))
    # p = 0.5: dice = 1 - (2*0.5 + 1) / (1 + 1 + 1)
    assert float(dice_loss(x, t, 1.0)) == pytest.approx(1 - 2 / 3)
    assert float(F.binary_cross_entropy_with_logits(x, t)) == pytest.approx(math.log(2))


def test_twins_loss_sums_terms():
    torch.manual_seed(0)
    b, h, w = 1, 8, 8
    out = {"geometry": [torch.rand(b, 1, h, w) for _ in range(3)], "uncertainty": torch.rand(b, 1, h, w) + 0.5,
           "pred_logits": torch.randn(b, 4, 3), "pred_masks": torch.randn(b, 4, h // 4, w // 4), "aux_outputs": []}
    gt = torch.rand(b, 1, h, w)
    sem = torch.zeros(b, h, w, dtype=torch.int64)
    losses = TwinsLoss(2, num_points=32)(out, geometry=gt, valid=None, parsing=sem)
    total = losses["geometry"] + losses["nll"] + losses["kl"] + losses["parsing"]
    assert float(losses["loss"]) == pytest.approx(float(total))
    only_parsing = TwinsLoss(2, num_points=32)(out, parsing=sem)
    assert "geometry" not in only_parsing and "loss_ce" in only_parsing


def test_kl_and_nll_are_trainable_on_their_own():
    torch.manual_seed(0)
    gt = torch.zeros(1, 1, 16, 16)
    pred = torch.randn(1, 1, 16, 16) * 2
    for name, fn in (("kl", uncertainty_kl), ("nll", laplace_nll)):
        log_sigma = torch.zeros(1, 1, 16, 16, requires_grad=True)
        opt = torch.optim.Adam([log_sigma], lr=0.05)
        history = []
        for _ in range(60):
            loss = fn(log_sigma.exp(), pred, gt)
            opt.zero_grad()
            loss.backward()
            opt.step()
            history.append(float(loss.detach()))
        assert history[-1] < 0.8 * history[0] if name == "kl" else history[-1] < history[0] - 0.3, (name, history[::10])


def test_match_layers_equals_one_layer_at_a_time():
    """Matching all decoder layers at once (one host transfer) gives, per layer, the matching of
    that layer alone with the same random points; images without targets match nothing, and a
    layer with non-finite predictions still gets a full matching."""
    g = torch.Generator().manual_seed(0)
    B, Q, K, H, W, L = 3, 7, 4, 12, 10, 4
    sem = torch.randint(0, K, (B, H, W), generator=g)
    targets = [{"masks": sem[b][None] == torch.arange(K)[:, None, None], "labels": torch.arange(K)} for b in range(B)]
    targets[1] = {"masks": torch.zeros(0, H, W, dtype=torch.bool), "labels": torch.zeros(0, dtype=torch.int64)}
    layers = [{"pred_logits": torch.randn(B, Q, K + 1, generator=g), "pred_masks": torch.randn(B, Q, H, W, generator=g)}
              for _ in range(L)]
    layers[2]["pred_masks"][0, 3] = float("nan")
    matcher = HungarianMatcher(num_points=50)
    torch.manual_seed(7)
    together = matcher.match_layers(layers, targets)
    assert len(together) == L and all(len(per) == B for per in together)
    for layer, per in zip(layers, together):
        torch.manual_seed(7)
        alone = matcher(layer, targets)
        for (s1, t1), (s2, t2) in zip(per, alone):
            assert torch.equal(s1, s2) and torch.equal(t1, t2)
        assert per[1][0].numel() == 0 and per[0][0].numel() == K


def _naive_match(matcher, layer: dict, targets: list[dict], coords: list) -> list:
    """Mask2Former's matcher written out per image (the reference for the batched one)."""
    from scipy.optimize import linear_sum_assignment

    from twins_rt.train.losses import batch_dice, batch_sigmoid_ce, point_sample
    out = []
    for b, tgt in enumerate(targets):
        if tgt["labels"].numel() == 0:
            out.append((torch.empty(0, dtype=torch.int64),) * 2)
            continue
        c = coords[b][None]
        tgt_m = point_sample(tgt["masks"][:, None].float(), c.expand(len(tgt["labels"]), -1, -1), align_corners=False)[:, 0]
        out_m = point_sample(layer["pred_masks"][b][:, None].float(), c.expand(layer["pred_masks"].shape[1], -1, -1),
                             align_corners=False)[:, 0]
        cost = (matcher.cost_mask * batch_sigmoid_ce(out_m, tgt_m) + matcher.cost_dice * batch_dice(out_m, tgt_m)
                - matcher.cost_class * layer["pred_logits"][b].softmax(-1)[:, tgt["labels"]])
        i, j = linear_sum_assignment(torch.nan_to_num(cost, nan=1e8, posinf=1e8, neginf=-1e8).numpy())
        out.append((torch.as_tensor(i), torch.as_tensor(j)))
    return out


def test_batched_matcher_equals_per_image_reference():
    """The batched matcher (every layer and image in one grid_sample) gives the assignment of the
    per-(layer, image) formulation on the same points: batch 3 with different target counts, an
    image without targets in the middle, Q != T, predictions at another resolution than the masks."""
    g = torch.Generator().manual_seed(3)
    B, Q, K, L = 3, 9, 5, 3
    counts = [3, 0, 5]
    targets = []
    for n in counts:
        sem = torch.randint(0, n or 1, (17, 13), generator=g)
        targets.append({"masks": sem[None] == torch.arange(n)[:, None, None], "labels": torch.randperm(K, generator=g)[:n]})
    layers = [{"pred_logits": torch.randn(B, Q, K + 1, generator=g), "pred_masks": torch.randn(B, Q, 9, 7, generator=g)}
              for _ in range(L)]
    matcher = HungarianMatcher(num_points=40)
    torch.manual_seed(11)
    together = matcher.match_layers(layers, targets)
    torch.manual_seed(11)
    draws = torch.rand(2, 40, 2)  # one draw per image with targets, in image order
    coords = [draws[0], None, draws[1]]
    for layer, per in zip(layers, together):
        for (s1, t1), (s2, t2), n in zip(per, _naive_match(matcher, layer, targets, coords), counts):
            assert torch.equal(s1, s2) and torch.equal(t1, t2) and len(s1) == min(n, Q)


def test_set_loss_of_all_layers_equals_the_per_layer_loss(monkeypatch):
    """The set loss computed for every decoder layer at once equals Mask2Former's per-layer
    ``loss_labels`` + ``loss_masks`` on the same matching and points, values and gradients:
    images with 3, 0 and 6 targets for 4 queries (one image has more targets than queries)."""
    import torch.nn.functional as F

    from twins_rt.train import losses as L
    grid = torch.stack(torch.meshgrid(torch.linspace(0.05, 0.95, 6), torch.linspace(0.1, 0.9, 5), indexing="ij"), -1)
    fixed = grid.reshape(1, -1, 2).double()  # the same 30 points for every mask, no randomness
    monkeypatch.setattr(L, "uncertain_point_coords", lambda logits, *a: fixed.to(logits).expand(logits.shape[0], -1, -1))
    g = torch.Generator().manual_seed(5)
    B, Q, K, n_layers = 3, 4, 6, 3
    targets = []
    for n in (3, 0, 6):
        sem = torch.randint(0, max(n, 1), (11, 9), generator=g)
        targets.append({"masks": (sem[None] == torch.arange(n)[:, None, None]).double(),
                        "labels": torch.randperm(K, generator=g)[:n]})
    layers = [{"pred_logits": torch.randn(B, Q, K + 1, generator=g, dtype=torch.float64, requires_grad=True),
               "pred_masks": torch.randn(B, Q, 7, 5, generator=g, dtype=torch.float64, requires_grad=True)}
              for _ in range(n_layers)]
    crit = L.SetCriterion(K, num_points=30)
    indices = crit.matcher.match_layers(layers, targets)
    got = crit._layers(layers, targets, 9.0, indices)
    for layer, per, out in zip(layers, indices, got):
        tc = torch.full((B, Q), K, dtype=torch.int64)
        for b, (src, j) in enumerate(per):
            tc[b, src] = targets[b]["labels"][j]
        ce = F.cross_entropy(layer["pred_logits"].transpose(1, 2), tc, crit.empty_weight.double())
        src = torch.cat([layer["pred_masks"][b, s] for b, (s, _) in enumerate(per)])[:, None]
        tgt = torch.cat([targets[b]["masks"][j] for b, (_, j) in enumerate(per)])[:, None]
        coords = fixed.expand(src.shape[0], -1, -1)
        pts, lab = (L.point_sample(x, coords, align_corners=False)[:, 0] for x in (src, tgt))
        want = {"loss_ce": ce, "loss_mask": L.sigmoid_ce_loss(pts, lab, 9.0), "loss_dice": L.dice_loss(pts, lab, 9.0)}
        for k, v in want.items():
            grads = torch.autograd.grad(v, [layer["pred_logits"], layer["pred_masks"]], allow_unused=True, retain_graph=True)
            grads_got = torch.autograd.grad(out[k], [layer["pred_logits"], layer["pred_masks"]], allow_unused=True,
                                            retain_graph=True)
            torch.testing.assert_close(out[k].double(), v, rtol=1e-5, atol=1e-7, msg=k)  # float32 inside
            for a, b in zip(grads_got, grads):
                assert (a is None) == (b is None), k
                if a is not None:
                    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7, msg=k)
        assert len(src) == 3 + 4  # min(Q, T) per image


def test_geometry_losses_issue_no_host_sync():
    """The sequence L1, the Laplace NLL and the KL term make no device -> host round trip (traced on the CPU:
    no ``_local_scalar_dense`` from ``.any()`` / ``float()`` and no ``nonzero`` from boolean
    indexing), and give the masked means; an empty mask gives 0 with a zero gradient."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from twins_rt.train.losses import masked_mean, sequence_l1_loss

    class Syncs(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.seen = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if str(func.overloadpacket) in ("aten._local_scalar_dense", "aten.nonzero", "aten.masked_select"):
                self.seen.append(str(func))
            return func(*args, **(kwargs or {}))

    g = torch.Generator().manual_seed(0)
    gt = torch.rand(2, 1, 6, 7, generator=g) * 10
    valid = torch.rand(2, 1, 6, 7, generator=g) > 0.3
    preds = [torch.rand(2, 1, 6, 7, generator=g, requires_grad=True) * 10 for _ in range(3)]
    sigma = torch.rand(2, 1, 6, 7, generator=g) + 0.5
    with Syncs() as mode:
        seq = sequence_l1_loss(preds, gt, valid)
        nll = laplace_nll(sigma, preds[-1], gt, valid)
        kl = uncertainty_kl(sigma, preds[-1], gt, valid)
    assert mode.seen == []
    # the KL equals SEDNet's formulation over the boolean-indexed valid pixels
    from twins_rt.train.losses import soft_histogram

    err = (preds[-1][:, 0] - gt[:, 0]).abs().detach()[valid[:, 0]]
    centres = err.mean() + (torch.logspace(0, math.log10(6), 11) - 1) * err.std()
    p, q = soft_histogram(err, centres), soft_histogram(sigma[:, 0][valid[:, 0]], centres)
    torch.testing.assert_close(kl, torch.sum(p * (p.log() - q.log())), rtol=1e-5, atol=1e-6)
    one = torch.zeros_like(valid)
    one[0, 0, 0, 0] = True
    s1 = sigma.clone().requires_grad_()
    k1 = uncertainty_kl(s1, preds[-1], gt, one)  # fewer than 2 valid pixels: 0, zero gradient
    k1.backward()
    assert float(k1.detach()) == 0.0 and torch.equal(s1.grad, torch.zeros_like(s1))
    m = valid[:, 0]
    want = sum(0.9 ** (2 - i) * (p[:, 0] - gt[:, 0]).abs()[m].mean() for i, p in enumerate(preds))
    torch.testing.assert_close(seq, want)
    torch.testing.assert_close(nll, ((preds[-1][:, 0] - gt[:, 0]).abs() / sigma[:, 0] + sigma[:, 0].log())[m].mean())
    x = torch.tensor([1.0, float("nan"), 3.0], requires_grad=True)
    torch.testing.assert_close(masked_mean(x, torch.tensor([True, False, True])), torch.tensor(2.0))
    empty = masked_mean(x, torch.zeros(3, dtype=torch.bool))
    empty.backward()
    assert float(empty.detach()) == 0.0 and torch.equal(x.grad, torch.zeros(3))
