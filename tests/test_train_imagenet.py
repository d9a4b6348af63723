"""The training recipe starts from ImageNet weights when the Hugging Face cache holds them
(the paper's set-up) and says so in one warning when it falls back to random init."""

from __future__ import annotations

import os
import subprocess
import sys

from _tiny_run import FAKE_ATTO_HF_CACHE

SCRIPT = r"""
import logging, os, torch, timm
from safetensors.torch import save_file
from twins_rt.train.config import ModelConfig
from twins_rt.train.loop import build_model, imagenet_init
logging.basicConfig(level=logging.INFO, format="LOG %(levelname)s %(message)s")
mc = ModelConfig(backbone="atto", num_classes=3, options=dict(decoder_layers=1, pixel_decoder_layers=1))
assert imagenet_init(mc) is mc                     # empty cache: random init, one warning
""" + FAKE_ATTO_HF_CACHE + r"""
chosen = imagenet_init(mc)
assert chosen.options["pretrained"].endswith("model.safetensors") and "pretrained" not in mc.options
model = build_model(chosen)
print("IMAGENET", bool((model.encoder.stem[0].weight == 0.5).all()))
explicit = ModelConfig(backbone="atto", num_classes=3, options=dict(pretrained=None))
assert imagenet_init(explicit) is explicit         # an explicit choice is kept
"""


def test_imagenet_weights_from_the_cache_else_one_warning(tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf")}
    env.pop("HF_HUB_CACHE", None)
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    logs = [ln for ln in (proc.stdout + proc.stderr).splitlines() if ln.startswith("LOG")]
    warnings = [ln for ln in logs if "random init" in ln]
    assert len(warnings) == 1 and "pretrained=true" in warnings[0]
    assert any("initialised from ImageNet weights" in ln for ln in logs)
    assert "IMAGENET True" in proc.stdout
