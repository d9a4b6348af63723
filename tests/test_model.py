"""TwInS model: contract shapes / ranges, backends agree, training lowers every loss, bad input.

Tiny shapes (64x128) and small decoders; the ConvNeXt is timm's ``atto`` except for one
contract test on ``tiny``.
"""

from __future__ import annotations

import pytest
import torch

import twins_rt
from twins_rt.models import TwinsConfig, count_model_parameters
from twins_rt.ops import BACKENDS
from twins_rt.train.losses import TwinsLoss, semantic_to_targets

H, W = 64, 128
SMALL = dict(pixel_decoder_layers=1, decoder_layers=2, decoder_dim=64, num_queries=6, decoder_heads=4,
             pixel_decoder_ffn=128, decoder_ffn=128, uncertainty_k=3, hidden_dim=32, uncertainty_hidden=16)
NUM_CLASSES = 4


def _model(geometry="stereo", parsing="semantic", backbone="atto", **kw):
    torch.manual_seed(0)
    return twins_rt.create_model(backbone, geometry=geometry, parsing=parsing, num_classes=NUM_CLASSES,
                                 backend="torch", **{**SMALL, **kw})


def _images(b=1, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, H, W, generator=g), torch.rand(b, 3, H, W, generator=g)


def _check_contract(out, b, d, iters, q):
    assert len(out["geometry"]) == iters
    for pred in out["geometry"]:
        assert pred.shape == (b, d, H, W) and torch.isfinite(pred).all()
        if d == 1:
            assert (pred >= 0).all(), "disparity must be >= 0"
    assert out["uncertainty"].shape == (b, 1, H, W) and (out["uncertainty"] > 0).all()
    assert out["pred_logits"].shape == (b, q, NUM_CLASSES + 1)
    assert out["pred_masks"].shape == (b, q, H // 4, W // 4)
    assert len(out["aux_outputs"]) == SMALL["decoder_layers"]


@pytest.mark.parametrize("geometry", ["stereo", "flow"])
@pytest.mark.parametrize("parsing", ["semantic", "instance"])
def test_forward_backward_contract(geometry, parsing):
    # flow uses the volume here (faster on the CPU); the default fused path runs in test_backends_agree
    model = _model(geometry, parsing, corr_impl="volume")
    t, s = _images(b=2)
    out = model(t, s, iters=3)
    d = 1 if geometry == "stereo" else 2
    _check_contract(out, 2, d, 3, SMALL["num_queries"])
    loss = (sum(p.abs().mean() for p in out["geometry"]) + out["uncertainty"].mean()
            + out["pred_logits"].mean() + out["pred_masks"].mean())
    loss.backward()
    enc = model.encoder.stem[0].weight.grad
    assert enc is not None and torch.isfinite(enc).all() and enc.abs().sum() > 0
    post = model.postprocess(out)
    if parsing == "semantic":
        assert post["semantic"].shape == (2, H, W) and post["semantic"].dtype == torch.int64
        assert 0 <= int(post["semantic"].min()) and int(post["semantic"].max()) < NUM_CLASSES
    else:
        assert len(post["instances"]) == 2
        for inst in post["instances"]:
            n = inst["labels"].shape[0]
            assert inst["masks"].shape == (n, H, W) and inst["masks"].dtype == torch.bool
            assert inst["scores"].shape == (n,) and inst["labels"].dtype == torch.int64


@pytest.mark.parametrize("fusion,context", [("ffm", "parsing"), ("none", "parsing"), ("cta", "independent")])
def test_ablation_switches(fusion, context):
    model = _model(fusion=fusion, context=context, cta_stages=4 if fusion == "cta" else 3)
    out = model(*_images(), iters=2)
    _check_contract(out, 1, 1, 2, SMALL["num_queries"])
    out["pred_masks"].mean().backward()


def test_tiny_backbone_contract_and_iters_differ_from_k():
    model = _model(backbone="tiny", uncertainty_k=4)
    out = model(*_images(), iters=6)  # K = 4 of 6 iterations are read
    _check_contract(out, 1, 1, 6, SMALL["num_queries"])


def _forward_backward(model, t, s):
    model.zero_grad(set_to_none=True)
    out = model(t, s, iters=2)
    g = torch.Generator().manual_seed(3)
    w = [torch.randn(p.shape, generator=g) for p in out["geometry"]]
    loss = (sum((p * wi).sum() for p, wi in zip(out["geometry"], w)) + out["uncertainty"].log().sum()
            + out["pred_masks"].sum() * 1e-2 + out["pred_logits"].sum())
    loss.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return out, grads


@pytest.mark.parametrize("backend", sorted(BACKENDS))
@pytest.mark.parametrize("geometry,corr_impl", [("stereo", "volume"), ("stereo", "fused"), ("flow", "fused")])
def test_backends_agree(backend, geometry, corr_impl):
    # an unavailable backend fails here (never skipped): CI installs all three
    assert BACKENDS[backend].unavailable_reason() is None, BACKENDS[backend].unavailable_reason()
    model = _model(geometry, corr_impl=corr_impl, uncertainty_detach=False)
    t, s = _images(seed=5)
    ref_out, ref_grads = _forward_backward(model.set_backend("torch"), t, s)
    out, grads = _forward_backward(model.set_backend(backend), t, s)
    for a, b in zip(ref_out["geometry"], out["geometry"]):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-4)
    for key in ("uncertainty", "pred_logits", "pred_masks"):
        torch.testing.assert_close(out[key], ref_out[key], rtol=1e-4, atol=1e-4)
    assert grads.keys() == ref_grads.keys()
    for name, g in ref_grads.items():
        scale = g.abs().max().clamp(min=1.0)
        torch.testing.assert_close(grads[name] / scale, g / scale, rtol=1e-3, atol=1e-3, msg=lambda m: f"{name}: {m}")


def test_the_model_with_the_opt_in_forwards_agrees_with_torch(warp_launches):
    """The whole model on Warp with the opt-in kernels the next GPU run times in it (the window
    stereo lookup and the matrix stereo backward, the px4 pairwise layer, the split4x4 deformable
    sampling, the vec linear attention forward and backward) gives the torch backend's outputs
    and gradients, and each of those kernels runs in it."""
    from twins_rt.kernel_config import kernel_config

    model = _model("stereo", corr_impl="fused", uncertainty_detach=False)
    t, s = _images(seed=5)
    ref_out, ref_grads = _forward_backward(model.set_backend("torch"), t, s)
    with kernel_config(stereo_forward="window", stereo_backward="matrix", pairwise_forward="px4",
                       deform_forward="split4x4", attention_forward="vec", attention_backward="vec"):
        out, grads = _forward_backward(model.set_backend("warp"), t, s)
    assert {"stereo_lookup_window", "stereo_grad_matrix", "lin_fwd_px4", "forward_split4x4", "state_vec", "attend_vec",
            "grad_rows_vec", "state_vec_w", "rows_phi_vec"} <= set(warp_launches), sorted(set(warp_launches))
    assert "stereo_pool_window" not in warp_launches  # the levels are pooled once, in torch (D-70)
    for a, b in zip(ref_out["geometry"], out["geometry"]):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-4)
    for key in ("uncertainty", "pred_logits", "pred_masks"):
        torch.testing.assert_close(out[key], ref_out[key], rtol=1e-4, atol=1e-4)
    for name, g in ref_grads.items():
        scale = g.abs().max().clamp(min=1.0)
        torch.testing.assert_close(grads[name] / scale, g / scale, rtol=1e-3, atol=1e-3, msg=lambda m: f"{name}: {m}")


def test_set_backend_reaches_every_op_module():
    model = _model()
    model.set_backend("warp")
    from twins_rt.models.twins import OPS_MODULES

    mods = [m for m in model.modules() if isinstance(m, OPS_MODULES)]
    assert len(mods) >= 5 and all(m.backend_for(op) == "warp" for m in mods for op in twins_rt.ops.OPS)
    with pytest.raises(ValueError, match="backend must be one of"):
        model.set_backend("cuda-magic")


@pytest.mark.parametrize("geometry,parsing", [("stereo", "semantic"), ("flow", "instance")])
def test_training_steps_lower_every_loss(geometry, parsing):
    torch.manual_seed(0)
    model = _model(geometry, parsing, corr_impl="volume")
    t, s = _images(b=1, seed=7)
    d = 1 if geometry == "stereo" else 2
    gt = torch.full((1, d, H, W), 3.0)
    gt[:, :, :, W // 2:] = 6.0
    valid = torch.ones(1, H, W, dtype=torch.bool)
    valid[:, :4] = False
    sem = torch.zeros(1, H, W, dtype=torch.int64)
    sem[:, H // 2:] = 2
    sem[:, :, :8] = 255
    targets = semantic_to_targets(sem, NUM_CLASSES) if parsing == "semantic" else \
        [{"masks": torch.stack([sem[0] == 0, sem[0] == 2]), "labels": torch.tensor([1, 3])}]
    loss_fn = TwinsLoss(NUM_CLASSES, num_points=512)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, eps=1e-8, weight_decay=1e-5)
    history = []
    for _ in range(8):
        torch.manual_seed(11)  # same sampling points every step
        losses = loss_fn(model(t, s, iters=3), geometry=gt, valid=valid, parsing=targets)
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        history.append({k: float(v.detach()) for k, v in losses.items()})
    # The KL term is left out: its target (the histogram of the current errors) moves as the
    # geometry trains, and it trades off against the NLL, so it is not monotone over 8 steps;
    # tests/test_losses.py checks that it is trainable on its own.
    for key in ("geometry", "nll", "loss_ce", "loss_mask", "loss_dice", "parsing", "loss"):
        assert history[-1][key] < history[0][key], f"{key} did not decrease: {[h[key] for h in history]}"


def test_bad_inputs():
    model = _model()
    t, s = _images()
    with pytest.raises(ValueError, match="multiples of 32"):
        model(t[..., :48, :], s[..., :48, :], iters=2)
    with pytest.raises(ValueError, match="same shape"):
        model(t, s[..., :, :96], iters=2)
    with pytest.raises(ValueError, match="iters"):
        model(t, s, iters=1)
    with pytest.raises(ValueError, match=r"backbone must be one of .*tiny"):
        twins_rt.create_model("huge")
    with pytest.raises(ValueError, match="geometry must be one of"):
        twins_rt.create_model("tiny", geometry="depth")
    with pytest.raises(ValueError, match="unknown create_model arguments"):
        twins_rt.create_model("tiny", decoder_layer=3)
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        twins_rt.create_model("atto", pretrained="/nonexistent/convnext.pth", **SMALL)


def test_pretrained_weights_load_from_local_file(tmp_path):
    import timm

    src = timm.create_model("convnext_atto", pretrained=False)
    path = tmp_path / "convnext_atto.pth"
    torch.save(src.state_dict(), path)
    model = twins_rt.create_model("atto", pretrained=str(path), **SMALL)
    torch.testing.assert_close(model.encoder.stages[2].blocks[1].conv_dw.weight, src.stages[2].blocks[1].conv_dw.weight)
    torch.save({"stem.0.weight": torch.zeros(3)}, path)
    with pytest.raises(ValueError, match="does not match"):
        twins_rt.create_model("atto", pretrained=str(path), **SMALL)


def test_parameter_counts_without_forward():
    parts = count_model_parameters("tiny")
    assert abs(parts["encoder"] / 1e6 - 27.82) < 0.01  # PLATFORM.md
    assert 50e6 < parts["total"] < 70e6
    assert TwinsConfig().uncertainty_k == 12


@pytest.mark.parametrize("backbone", ["tiny", "small", "base", "large"])
def test_default_counts_within_5_percent_of_table_vii(backbone):
    from twins_rt.models import PAPER_PARAMS_M

    assert TwinsConfig().cta_stages == 4  # the spec: the adapter on stages 1-4
    total = count_model_parameters(backbone)["total"] / 1e6
    assert abs(total - PAPER_PARAMS_M[backbone]) / PAPER_PARAMS_M[backbone] < 0.05, total
    ablation = count_model_parameters(backbone, cta_stages=3)["total"] / 1e6
    assert ablation < total - 8  # stage 4 pass-through stays available, and is smaller


def test_params_and_profile_commands(tmp_path, capsys, monkeypatch):
    import json

    import twins_rt.deploy.report as report
    from twins_rt.cli import main

    assert main(["params", "--backbones", "tiny,large"]) == 0
    text = capsys.readouterr().out
    assert "| tiny | 65.57 | 27.82 |" in text and "| tiny | 56.61 | 27.82 |" in text  # 4 stages, then 3
    assert "adapter on 4 stages" in text and "adapter on 3 stages" in text and "275.89" in text
    real = report.InferenceEngine
    monkeypatch.setattr(report, "InferenceEngine", lambda p, device=None, model_overrides=None, **kw: real(
        p, device=device, model_overrides={k: v for k, v in SMALL.items()}))
    assert main(["profile", "--backbones", "atto", "--size", f"{W}x{H}", "--iters", "2", "--device", "cpu",
                 "--warmup", "0", "--runs", "2", "--backend", "torch", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "profile.json").read_text())
    assert len(rows) == 1 and rows[0]["median_ms"] > 0 and rows[0]["iters"] == 2
    assert set(rows[0]["backends"].values()) == {"torch"} and rows[0]["role"] == "profile"
    assert {p.name for p in tmp_path.iterdir()} == {"profile.json", "profile.md", "profile.png"}
    assert main(["profile", "--backbones", "atto", "--precision", "fp16", "--device", "cpu",
                 "--out", str(tmp_path)]) == 2
    assert "'precision' = 'fp16' is not supported on device 'cpu'" in capsys.readouterr().err


def test_instance_inference_with_every_detection_filtered_out():
    from twins_rt.models.mask2former import instance_inference

    logits = torch.zeros(2, 3, 4)
    logits[..., 0] = 10.0  # every query says class 0 ...
    masks = torch.randn(2, 3, 4, 5)
    res = instance_inference(logits, masks, (8, 10), topk=2, thing_classes=(2,))  # ... but only class 2 counts
    assert len(res) == 2
    for r in res:
        assert r["masks"].shape == (0, 8, 10) and r["labels"].numel() == 0 and r["scores"].numel() == 0


def test_convgru_fused_gates_match_raft_stereo_layout():
    """ConvGRU's stacked z/r convolution is RAFT-Stereo's GRU: old state dicts with separate
    convz / convr load into it, and the output equals the textbook formula."""
    from twins_rt.models.geometry import ConvGRU

    torch.manual_seed(0)
    gru = ConvGRU(4, 6).double()
    h, x1, x2 = torch.rand(2, 4, 5, 7).double(), torch.rand(2, 2, 5, 7).double(), torch.rand(2, 4, 5, 7).double()
    cz, cr, cq = (torch.rand(2, 4, 5, 7).double() for _ in range(3))
    old = {k: v.clone() for k, v in gru.state_dict().items() if not k.startswith("convzr")}
    for kind in ("weight", "bias"):
        old[f"convz.{kind}"], old[f"convr.{kind}"] = gru.state_dict()[f"convzr.{kind}"].chunk(2)
    loaded = ConvGRU(4, 6).double()
    loaded.load_state_dict(old)
    assert all(torch.equal(a, b) for a, b in zip(gru.state_dict().values(), loaded.state_dict().values()))
    wz, wr = gru.convzr.weight.chunk(2)
    bz, br = gru.convzr.bias.chunk(2)
    hx = torch.cat([h, x1, x2], 1)
    z = torch.sigmoid(torch.nn.functional.conv2d(hx, wz, bz, padding=1) + cz)
    r = torch.sigmoid(torch.nn.functional.conv2d(hx, wr, br, padding=1) + cr)
    q = torch.tanh(gru.convq(torch.cat([r * h, x1, x2], 1)) + cq)
    expected = (1 - z) * h + z * q
    torch.testing.assert_close(gru(h, (cz, cr, cq), x1, x2), expected)
    torch.testing.assert_close(gru(h, (torch.cat([cz, cr], 1), cq), x1, x2), expected)


def test_update_block_stacked_heads_are_raft_stereos_two_heads():
    """The delta and mask heads' first convolutions are one (``heads``): RAFT-Stereo's
    ``delta_head`` / ``mask_head`` state dicts load into it, and the outputs equal the two
    separate sequentials."""
    from torch import nn

    from twins_rt.models.geometry import UpdateBlock

    torch.manual_seed(0)
    hd, d = 8, 1
    block = UpdateBlock(corr_channels=9, state_dim=d, hidden_dim=hd).double()
    delta = nn.Sequential(nn.Conv2d(hd, 256, 3, padding=1), nn.ReLU(), nn.Conv2d(256, d, 3, padding=1)).double()
    mask = nn.Sequential(nn.Conv2d(hd, 256, 3, padding=1), nn.ReLU(), nn.Conv2d(256, 144, 1)).double()
    old = {k: v.clone() for k, v in block.state_dict().items() if not k.startswith(("heads", "delta_out", "mask_out"))}
    old.update({f"delta_head.{k}": v for k, v in delta.state_dict().items()})
    old.update({f"mask_head.{k}": v for k, v in mask.state_dict().items()})
    block.load_state_dict(old)  # strict: every old key is consumed, every new one filled
    hidden = [torch.rand(2, hd, 8, 12).double(), torch.rand(2, hd, 4, 6).double(), torch.rand(2, hd, 2, 3).double()]
    context = [tuple(torch.rand(2, k * hd, *h.shape[2:]).double() for k in (2, 1)) for h in hidden]
    corr, state = torch.rand(2, 9, 8, 12).double(), torch.rand(2, d, 8, 12).double()
    new_hidden, dl, mk = block(hidden, context, corr, state)
    torch.testing.assert_close(dl, delta(new_hidden[0]))
    torch.testing.assert_close(mk, 0.25 * mask(new_hidden[0]))


def test_whole_model_state_dicts_of_the_old_layouts_pass_the_checkpoint_check_and_load():
    """A whole-model state dict with RAFT-Stereo's ``convz`` / ``convr`` and ``delta_head`` /
    ``mask_head`` keys passes ``_state.check_state_fits`` (the CLI's infer / eval / resume
    check, which compares key names) and loads to the same weights."""
    from twins_rt._state import check_state_fits, load_state_checked
    from twins_rt.errors import CheckpointError

    model = _model()
    new = model.state_dict()
    old = {}
    for k, v in new.items():
        head, _, tail = k.rpartition(".")
        if head.endswith("convzr"):
            z, r = v.chunk(2)
            old[f"{head[:-2]}z.{tail}"], old[f"{head[:-2]}r.{tail}"] = z.clone(), r.clone()
        elif head.endswith("update.heads"):
            d, m = v.chunk(2)
            base = head[: -len("heads")]
            old[f"{base}delta_head.0.{tail}"], old[f"{base}mask_head.0.{tail}"] = d.clone(), m.clone()
        elif head.endswith(("update.delta_out", "update.mask_out")):
            base, name = head.rsplit(".", 1)
            old[f"{base}.{name.replace('_out', '_head')}.2.{tail}"] = v.clone()
        else:
            old[k] = v.clone()
    assert any(".convz." in k for k in old) and any("delta_head.0." in k for k in old)
    fresh = _model()
    with torch.no_grad():
        for t in fresh.parameters():
            t.zero_()
    load_state_checked(fresh, old, "old.pt")
    assert all(torch.equal(fresh.state_dict()[k], v) for k, v in new.items())
    del old[next(k for k in old if "mask_head.2." in k)]
    with pytest.raises(CheckpointError, match="missing"):
        check_state_fits(fresh, old, "partial.pt")


def test_initial_hidden_state_can_be_negative_and_old_state_dicts_load():
    """Decision D-10: the GRU hidden state starts as tanh(GN(Conv1x1(F_e))) (RAFT-Stereo's
    tanh, no ReLU), so it reaches (-1, 0); the parameter names are those of the ReLU version."""
    from twins_rt.models.twins import hidden_init

    model = _model().eval()
    seen = {}

    def grab(module, args):
        seen["hidden"] = [h.detach().clone() for h in args[2]]

    handle = model.refinement.register_forward_pre_hook(grab)
    with torch.no_grad():
        model(*_images(), iters=2)
    handle.remove()
    assert len(seen["hidden"]) == 3
    for h in seen["hidden"]:
        assert h.min() < -0.05 and h.max() > 0.05 and h.abs().max() < 1.0  # both signs, inside tanh's range
    # exactly the alignment's conv and GroupNorm, then tanh (the ReLU is skipped)
    align = model.align_early[0]
    x = torch.randn(2, align[0].in_channels, 8, 8)
    assert torch.allclose(hidden_init(align, x), torch.tanh(align[1](align[0](x))))
    assert (hidden_init(align, x) < 0).any() and (align(x) >= 0).all()  # the context path keeps Eq. 2's ReLU
    # a state dict of the earlier model (same modules: Conv1x1, GroupNorm, ReLU) loads strictly
    keys = {k for k in model.state_dict() if k.startswith("align_early.0.")}
    assert keys == {"align_early.0.0.weight", "align_early.0.0.bias", "align_early.0.1.weight", "align_early.0.1.bias"}
    other = _model()
    other.load_state_dict(model.state_dict(), strict=True)


def test_op_backends_table_is_the_one_channel(monkeypatch):
    """``set_op_backends`` and ``set_backend`` write one per-op table into every op module;
    each op call passes its entry as ``backend=`` (strict); ``auto`` rows are dropped and bad
    tables are refused naming the key."""
    from twins_rt.models.twins import OPS_MODULES

    model = _model()
    model.set_op_backends({"corr_lookup_fused": "warp", "linear_attention": "auto", "corr_lookup": "opencl"})
    assert model.op_backends == {"corr_lookup_fused": "warp", "corr_lookup": "opencl"} and model.backend is None
    mods = [m for m in model.modules() if isinstance(m, OPS_MODULES)]
    assert all(m.backend_for("corr_lookup_fused") == "warp" and m.backend_for("linear_attention") is None for m in mods)
    model.set_backend("torch")
    assert set(model.op_backends) == set(twins_rt.ops.OPS) and set(model.op_backends.values()) == {"torch"}
    with pytest.raises(ValueError, match=r"set_op_backends: unknown op 'corr_magic'"):
        model.set_op_backends({"corr_magic": "warp"})
    with pytest.raises(ValueError, match=r"set_op_backends\['corr_lookup'\] must be 'auto' or one of"):
        model.set_op_backends({"corr_lookup": "cuda-magic"})
    # a forward hands each op its entry as the explicit backend= (what makes it strict)
    from twins_rt.ops import _wiring

    seen = {}
    real = _wiring.select_backend

    def spy(op, backend, *args, **kwargs):
        seen.setdefault(op, set()).add(backend)
        return real(op, backend, *args, **kwargs)

    monkeypatch.setattr(_wiring, "select_backend", spy)
    model.set_op_backends({"pairwise_sqdiff_linear": "warp", "linear_attention": "torch"})
    model(*_images(), iters=3)
    assert seen["pairwise_sqdiff_linear"] == {"warp"} and seen["linear_attention"] == {"torch"}
    assert all(v == {None} for op, v in seen.items() if op not in ("pairwise_sqdiff_linear", "linear_attention"))


def test_inference_shortcut_keeps_the_outputs():
    """Eval mode computes each decoder layer's attention mask from mask features resized once
    (not by resizing every layer's full mask logits) and no aux outputs: pred_logits and
    pred_masks equal the training path's (``inference_shortcut = False``) in float64, with 9
    decoder layers so every attention size is used three times; the whole model in eval mode
    returns the contract's outputs."""
    from twins_rt.models.mask2former import MaskedTransformerDecoder

    torch.manual_seed(0)
    decoder = MaskedTransformerDecoder(NUM_CLASSES, dim=32, layers=9, queries=6, heads=4, ffn=64, mask_dim=32)
    decoder = decoder.double().eval()
    g = torch.Generator().manual_seed(2)
    multi_scale = [torch.randn(2, 32, 2 * f, 4 * f, generator=g, dtype=torch.float64) for f in (1, 2, 4)]
    mask_features = torch.randn(2, 32, 16, 32, generator=g, dtype=torch.float64)
    assert decoder.inference_shortcut
    with torch.no_grad():
        short = decoder(multi_scale, mask_features)
        decoder.inference_shortcut = False
        full = decoder(multi_scale, mask_features)
    assert short["aux_outputs"] == [] and len(full["aux_outputs"]) == 9
    torch.testing.assert_close(short["pred_logits"], full["pred_logits"], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(short["pred_masks"], full["pred_masks"], rtol=1e-9, atol=1e-9)
    decoder.inference_shortcut = True
    assert len(decoder.train()(multi_scale, mask_features)["aux_outputs"]) == 9  # training keeps deep supervision
    model = _model().eval()
    with torch.no_grad():
        out = model(*_images(b=2), iters=3)
    assert out["aux_outputs"] == [] and out["pred_masks"].shape == (2, SMALL["num_queries"], H // 4, W // 4)


def _naive_ms_deform_attn(value, shapes, locations, weights):
    """Multi-scale deformable attention written out point by point: bilinear sampling with
    zero padding, ``align_corners=False`` (pixel x = loc_x * W - 0.5), weighted sum."""
    n, _, m, d = value.shape
    _, lq, _, nl, p, _ = locations.shape
    out = value.new_zeros(n, lq, m, d)
    start = 0
    for lid, (h, w) in enumerate(shapes):
        v = value[:, start:start + h * w].reshape(n, h, w, m, d)
        start += h * w
        x = locations[:, :, :, lid, :, 0] * w - 0.5  # (n, lq, m, p)
        y = locations[:, :, :, lid, :, 1] * h - 0.5
        x0, y0 = x.floor(), y.floor()
        for dx in (0, 1):
            for dy in (0, 1):
                xi, yi = x0 + dx, y0 + dy
                wt = (1 - (x - xi).abs()) * (1 - (y - yi).abs())
                inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
                xc, yc = xi.clamp(0, w - 1).long(), yi.clamp(0, h - 1).long()
                bi = torch.arange(n).view(n, 1, 1, 1).expand_as(xc)
                mi = torch.arange(m).view(1, 1, m, 1).expand_as(xc)
                sample = v[bi, yc, xc, mi]  # (n, lq, m, p, d)
                coef = (wt * inside * weights[:, :, :, lid]).unsqueeze(-1)
                out = out + (coef * sample).sum(3)
    return out.reshape(n, lq, m * d)


def test_ms_deform_attn_reference_matches_a_point_by_point_sum():
    """The per-level weighted sum (the ms_deform_attn op's reference, which the model's torch path
    runs) equals the deformable attention written out point by point, forward and every
    gradient, with sampling points outside the maps (zero padding)."""
    from twins_rt.ops import REFERENCES

    torch.manual_seed(0)
    shapes = [(3, 5), (2, 3)]
    n, m, d, lq, p = 2, 2, 3, 7, 3
    value = torch.randn(n, sum(h * w for h, w in shapes), m, d, dtype=torch.float64, requires_grad=True)
    locations = (torch.rand(n, lq, m, len(shapes), p, 2, dtype=torch.float64) * 1.4 - 0.2).requires_grad_()
    weights = torch.rand(n, lq, m, len(shapes), p, dtype=torch.float64, requires_grad=True)
    out = REFERENCES["ms_deform_attn"](value, locations, weights, shapes=tuple(shapes))
    ref = _naive_ms_deform_attn(value, shapes, locations, weights)
    torch.testing.assert_close(out, ref)
    g = torch.randn_like(out)
    grads = torch.autograd.grad(out, (value, locations, weights), g)
    grads_ref = torch.autograd.grad(ref, (value, locations, weights), g)
    for a, b in zip(grads, grads_ref):
        torch.testing.assert_close(a, b)
