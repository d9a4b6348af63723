"""A one-step `twins-rt train` run of the tiny test model (shared by the command tests)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from twins_rt.cli import main

_TINY = dict(pixel_decoder_layers=1, decoder_layers=1, decoder_dim=32, num_queries=4, decoder_heads=2,
             pixel_decoder_ffn=32, decoder_ffn=32, hidden_dim=16, uncertainty_k=2, uncertainty_hidden=8,
             corr_levels=2, corr_radius=2)
SCALE = ["--backbone", "atto", "--iters", "2", "--crop", "64x32", "--data-opt", "num_samples=2",
         "--data-opt", "num_objects=[1,2]", "--loss-opt", "num_points=64", "--backend", "torch", "--no-progress",
         *[a for k, v in _TINY.items() for a in ("--model-opt", f"{k}={v}")]]


def train_tiny(out: Path, *extra: str) -> Path:
    assert main(["train", "--steps", "1", "--out", str(out), "--device", "cpu", *SCALE, *extra]) == 0
    return out / "checkpoint_last.pt"


def write_image(path: Path, img: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)
    return path


def textured_pair(h: int, w: int, shift: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    left = cv2.GaussianBlur(rng.integers(0, 255, (h, w + shift, 3), dtype=np.uint8), (3, 3), 0)
    return left[:, shift:].copy(), left[:, :w].copy()


# Script lines (run in a subprocess with HF_HOME set) that put timm's convnext_atto.d2_in1k
# weights, every float set to 0.5, into the Hugging Face cache, as a download would.
FAKE_ATTO_HF_CACHE = r"""
import os, torch, timm
from safetensors.torch import save_file
hub = os.path.join(os.environ["HF_HOME"], "hub", "models--timm--convnext_atto.d2_in1k")
os.makedirs(os.path.join(hub, "snapshots", "abc"), exist_ok=True)
os.makedirs(os.path.join(hub, "refs"), exist_ok=True)
open(os.path.join(hub, "refs", "main"), "w").write("abc")
sd = {k: torch.full_like(v, 0.5) if v.is_floating_point() else v
      for k, v in timm.create_model("convnext_atto").state_dict().items()}
save_file(sd, os.path.join(hub, "snapshots", "abc", "model.safetensors"))
"""
