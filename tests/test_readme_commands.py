"""Every ``twins-rt`` command in the code blocks of README.md and benchmarks/README.md runs.

How each command is run (``RUNS`` below; a README command missing from it fails
``test_every_readme_command_has_a_run``):

- The quick start runs exactly as written, in the README's order, in one folder: ``info``,
  ``train --config quickstart_cpu`` (the shipped quick-start profile, a few minutes on 2 cores),
  ``eval``, ``demo`` and ``infer`` on the pair the demo wrote, and the motorcycle ``eval`` with
  the SGBM baseline.
- The long training commands (45 minutes on the CPU, 20 on a GPU) are parsed exactly as written
  by the real CLI parser and build their first training batch through the loop's own data
  pipeline (``test_train_commands_as_written_build_their_data``); ``test_readme_commands_in_order``
  then runs them for 2 steps at tiny scale (``SCALE`` appended: timm's ConvNeXt-atto, one-layer
  decoders, 2 iterations, 32x64 crops), as ``RUNS`` states. The semi-supervised line keeps the
  quick-start profile (its ``--init`` must fit it) and runs 2 steps.
- ``twins-rt check`` runs exactly as written.
- ``torchrun --nproc-per-node 2 -m twins_rt train ...`` (a template: ``...``) is not run
  here: ``tests/test_train_ddp.py::test_ddp_two_gloo_processes`` trains through DDP with two
  gloo processes; ``test_torchrun_line_is_covered_by_the_ddp_test`` checks that test exists.
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest
import torch

from twins_rt import cli

ROOT = Path(__file__).resolve().parent.parent
READMES = (ROOT / "README.md", ROOT / "benchmarks" / "README.md")

# tests/test_train.py's tiny model (TINY) and data, as CLI flags
_TINY_MODEL = dict(pixel_decoder_layers=1, decoder_layers=1, decoder_dim=32, num_queries=4, decoder_heads=2,
                   pixel_decoder_ffn=32, decoder_ffn=32, hidden_dim=16, uncertainty_k=2, uncertainty_hidden=8,
                   corr_levels=2, corr_radius=2)
SCALE = ["--backbone", "atto", "--iters", "2", "--crop", "64x32", "--data-opt", "num_samples=3",
         "--data-opt", "size=[32,64]", "--loss-opt", "num_points=64", "--backend", "torch", "--no-progress",
         *[a for k, v in _TINY_MODEL.items() for a in ("--model-opt", f"{k}={v}")]]

QUICK = "runs/quick/checkpoint_last.pt"


def _as_written(cmd: str) -> tuple[str, list[str], str]:
    return ("as written", shlex.split(cmd)[1:], "main")


# README command -> how it runs: ("as written" | "scaled", argv, folder) or ("ddp test", None, None)
RUNS: dict[str, tuple[str, list[str] | None, str | None]] = {
    c: _as_written(c) for c in (
        "twins-rt check",
        "twins-rt info",
        "twins-rt train --config quickstart_cpu --out runs/quick",
        f"twins-rt eval --weights {QUICK} --max-samples 8 --out runs/quick/eval",
        f"twins-rt demo --weights {QUICK} --out runs/quick/demo",
        f"twins-rt infer --weights {QUICK} --left runs/quick/demo/input/left.png "
        "--right runs/quick/demo/input/right.png --out runs/quick/mine",
        f"twins-rt eval --weights {QUICK} --data motorcycle --baseline sgbm --out runs/quick/motorcycle",
    )
}
RUNS.update({
    "twins-rt train --config flyingshapes_stereo_cpu --out runs/fs":
        ("scaled", ["train", "--config", "flyingshapes_stereo_cpu", "--out", "runs/fs", "--steps", "2", *SCALE], "main"),
    "twins-rt train --config flyingshapes_stereo --out runs/fs-gpu":
        ("scaled", ["train", "--config", "flyingshapes_stereo", "--out", "runs/fs-gpu", "--steps", "2",
                    "--device", "cpu", "--batch-size", "1", *SCALE], "main"),
    f"twins-rt train --mode semi --config quickstart_cpu --init {QUICK} --out runs/quick-semi":
        ("scaled", ["train", "--mode", "semi", "--config", "quickstart_cpu", "--init", QUICK, "--out",
                    "runs/quick-semi", "--steps", "2", "--no-progress"], "main"),
    "torchrun --nproc-per-node 2 -m twins_rt train ...": ("ddp test", None, None),
})


def readme_commands() -> list[str]:
    """``twins-rt`` / ``torchrun`` commands of the fenced code blocks, comments stripped,
    ``a && twins-rt b`` split, in file order."""
    out = []
    for path in READMES:
        blocks = re.findall(r"^```[^\n]*\n(.*?)^```", path.read_text(), flags=re.S | re.M)
        for block in blocks:
            for line in block.splitlines():
                code = line.split(" #", 1)[0].strip()
                for part in (p.strip() for p in code.split("&&")):
                    if part.startswith(("twins-rt ", "torchrun ")):
                        out.append(" ".join(part.split()))
    return out


def test_every_readme_command_has_a_run() -> None:
    found = readme_commands()
    assert "twins-rt train --config quickstart_cpu --out runs/quick" in found  # the extraction works
    missing = [c for c in found if c not in RUNS]
    assert not missing, f"README commands without a run in tests/test_readme_commands.py RUNS: {missing}"
    stale = [c for c in RUNS if c not in found]
    assert not stale, f"RUNS entries no longer in the READMEs: {stale}"
    for cmd, (how, argv, _) in RUNS.items():
        if how == "as written":
            assert argv == shlex.split(cmd)[1:], f"{cmd!r} is marked as written but runs {argv}"


@pytest.mark.parametrize("cmd", [c for c in RUNS if c.startswith("twins-rt train")])
def test_train_commands_as_written_build_their_data(cmd: str) -> None:
    """The command exactly as written, defaults and profile included, up to its first training batch."""
    from twins_rt.commands.train import build_config
    from twins_rt.data.registry import build_dataset
    from twins_rt.train.loop import StepBatches

    parser, _ = cli.build_parser()
    args = parser.parse_args(shlex.split(cmd)[1:])
    config = build_config(args)
    dataset = build_dataset(config.data)
    batches = StepBatches(dataset, batch_size=config.batch_size, seed=config.seed, rank=0, world=1,
                          crop=config.crop, mode=config.mode)
    batch = batches[0]
    assert tuple(config.data.options["size"]) == config.crop
    views = batch if config.mode == "semi" else (batch,)
    for view in views:
        img = next(v for k, v in view.items() if torch.is_tensor(v) and v.dim() == 4)
        assert tuple(img.shape[-2:]) == config.crop and img.shape[0] == config.batch_size


def _log(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_readme_commands_in_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """The README's sequence in one folder; see the module docstring."""
    folders = {"main": tmp_path / "main"}
    for folder in folders.values():
        folder.mkdir()
    for cmd in readme_commands():
        how, argv, where = RUNS[cmd]
        if argv is None:
            continue
        monkeypatch.chdir(folders[where])
        rc = cli.main(argv)
        assert rc == 0, f"{cmd!r} ({how}: twins-rt {' '.join(argv)}) exited with {rc}"

    main = folders["main"]
    quick = _log(main / "runs/quick/log.jsonl")
    assert max(r.get("step", 0) for r in quick) == 30 and (main / QUICK).is_file()
    metrics = json.loads((main / "runs/quick/eval/metrics.json").read_text())
    assert "epe" in {k.lower() for k in metrics}, sorted(metrics)
    demo = json.loads((main / "runs/quick/demo/demo.json").read_text())
    assert demo["trained"] and demo["epe"] >= 0
    assert (main / "runs/quick/mine/disparity.pfm").is_file()
    motorcycle = (main / "runs/quick/motorcycle/metrics.md").read_text()
    assert "sgbm" in motorcycle.lower()
    for run in ("fs", "fs-gpu", "quick-semi"):
        log = _log(main / "runs" / run / "log.jsonl")
        assert max(r.get("step", 0) for r in log) == 2 and (main / "runs" / run / "checkpoint_last.pt").is_file()


def test_torchrun_line_is_covered_by_the_ddp_test() -> None:
    text = (ROOT / "tests" / "test_train_ddp.py").read_text()
    assert "def test_ddp_two_gloo_processes" in text and "DistributedDataParallel" in text and "trainer.run()" in text


def test_synthetic_scene_size_follows_the_crop() -> None:
    """The decision in ``twins_rt.train.config``: scenes follow the crop unless a size is given."""
    from twins_rt.data import DataConfig
    from twins_rt.train import TrainConfig

    data = DataConfig()
    config = TrainConfig(data=data, crop=(64, 128))
    assert config.data.options["size"] == [64, 128] and data.options == {}  # the caller's config is not changed
    assert "size" not in TrainConfig(crop=None).data.options  # full images: the scenes keep their default
    assert TrainConfig(data=DataConfig(options={"size": [96, 160]}), crop=(64, 128)).data.options["size"] == [96, 160]
    with pytest.raises(ValueError, match=r"TrainConfig\.crop: expected \(H, W\) at most the synthetic scene size "
                                         r"data\.options\.size = \(64, 128\), got \(256, 512\)"):
        TrainConfig(data=DataConfig(options={"size": [64, 128]}))
