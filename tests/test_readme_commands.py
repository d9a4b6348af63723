"""Every ``twins-rt`` command in the code blocks of README.md and benchmarks/README.md runs
(issue 11, item 5: ``twins-rt train --steps 200 --backbone tiny --out runs/sup`` stopped in
RandomCrop because the default crop, 256x512, was larger than the default SyntheticScenes,
128x256; SyntheticScenes now follow the crop, see ``twins_rt.train.config``).

How each command is run (``RUNS`` below; a README command missing from it fails
``test_every_readme_command_has_a_run``):

- ``twins-rt check`` runs exactly as written (about 10 s on 2 cores).
- The ``twins-rt train`` commands are long runs (200 / 20000 / 1000 steps of the Tiny model
  at 256x512: about 80 s a step on 2 cores). ``test_train_commands_as_written_build_their_data``
  parses each one exactly as written with the real CLI parser and fetches its first
  training batch through the loop's own data pipeline, with the default crop and scene size
  (that is where the RandomCrop error was raised). ``test_readme_commands_in_order`` then
  runs them end to end at tiny scale, in the README's order in one folder, with only
  these changes, each stated in ``RUNS``: ``--steps 200`` -> ``2``; ``--max-minutes 30`` ->
  ``0.05`` (``--steps 20000`` kept: the budget must stop the run, which is what the
  command shows); the semi run (default 1000 steps) gets ``--steps 2``; and every train
  command gets the scale flags of ``tests/test_train.py`` appended (``SCALE``: timm's
  ConvNeXt-atto backbone, one-layer decoders, 2 iterations, 32x64 crop with 3 scenes of
  that size, 64 loss points). The max-minutes command is an alternative to the first one
  and writes its own ``runs/sup-30min`` (``--out`` into a folder holding a run is refused
  without ``--resume`` / ``--overwrite``, issue 11 item 2), so all run in one folder.
- ``twins-rt eval`` runs exactly as written, on the checkpoint the (scaled) first command
  wrote (the model and scene size come from the checkpoint).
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
         "--data-opt", "num_objects=[1,2]", "--loss-opt", "num_points=64", "--backend", "torch", "--no-progress",
         *[a for k, v in _TINY_MODEL.items() for a in ("--model-opt", f"{k}={v}")]]

# README command -> how it runs: ("as written" | "scaled", argv, folder) or ("ddp test", None, None)
RUNS: dict[str, tuple[str, list[str] | None, str | None]] = {
    "twins-rt check": ("as written", ["check"], "main"),
    "twins-rt train --steps 200 --backbone tiny --out runs/sup":
        ("scaled", ["train", "--steps", "2", "--backbone", "tiny", "--out", "runs/sup", *SCALE], "main"),
    "twins-rt train --steps 20000 --max-minutes 30 --out runs/sup-30min":
        ("scaled", ["train", "--steps", "20000", "--max-minutes", "0.05", "--out", "runs/sup-30min", *SCALE], "main"),
    "twins-rt train --mode semi --init runs/sup/checkpoint_last.pt --out runs/semi":
        ("scaled", ["train", "--mode", "semi", "--init", "runs/sup/checkpoint_last.pt", "--out", "runs/semi",
                    "--steps", "2", *SCALE], "main"),
    "twins-rt eval --checkpoint runs/sup/checkpoint_last.pt --out runs/sup/eval":
        ("as written", ["eval", "--checkpoint", "runs/sup/checkpoint_last.pt", "--out", "runs/sup/eval"], "main"),
    "torchrun --nproc-per-node 2 -m twins_rt train ...": ("ddp test", None, None),
    "twins-rt demo --weights runs/sup/checkpoint_last.pt --out runs/sup/demo":
        ("as written", ["demo", "--weights", "runs/sup/checkpoint_last.pt", "--out", "runs/sup/demo"], "main"),
}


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
    assert "twins-rt train --steps 200 --backbone tiny --out runs/sup" in found  # the extraction works
    missing = [c for c in found if c not in RUNS]
    assert not missing, f"README commands without a run in tests/test_readme_commands.py RUNS: {missing}"
    stale = [c for c in RUNS if c not in found]
    assert not stale, f"RUNS entries no longer in the READMEs: {stale}"
    for cmd, (how, argv, _) in RUNS.items():
        if how == "as written":
            assert argv == shlex.split(cmd)[1:], f"{cmd!r} is marked as written but runs {argv}"


@pytest.mark.parametrize("cmd", [c for c in RUNS if c.startswith("twins-rt train")])
def test_train_commands_as_written_build_their_data(cmd: str) -> None:
    """The command exactly as written, defaults included, up to its first training batch."""
    from twins_rt.commands.train import build_config
    from twins_rt.data.registry import build_dataset
    from twins_rt.train.loop import StepBatches

    parser, _ = cli.build_parser()
    args = parser.parse_args(shlex.split(cmd)[1:])
    config = build_config(args)
    dataset = build_dataset(config.data)
    batches = StepBatches(dataset, batch_size=config.batch_size, seed=config.seed, rank=0, world=1,
                          crop=config.crop, mode=config.mode)
    batch = batches[0]  # raised "RandomCrop.size: expected at most the image size" before the fix
    assert config.crop == (256, 512)  # the paper's crop stays the default
    assert config.data.name == "synthetic" and tuple(config.data.options["size"]) == config.crop
    views = batch if config.mode == "semi" else (batch,)
    for view in views:
        img = next(v for k, v in view.items() if torch.is_tensor(v) and v.dim() == 4)
        assert tuple(img.shape[-2:]) == config.crop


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
    demo = json.loads((main / "runs/sup/demo/demo.json").read_text())
    assert demo["trained"] and demo["epe"] >= 0 and (main / "runs/sup/demo/disparity.png").is_file()
    sup = _log(main / "runs/sup/log.jsonl")
    assert (main / "runs/sup/checkpoint_last.pt").is_file() and max(r.get("step", 0) for r in sup) == 2
    semi = _log(main / "runs/semi/log.jsonl")
    assert (main / "runs/semi/checkpoint_last.pt").is_file() and max(r.get("step", 0) for r in semi) == 2
    stopped = _log(main / "runs/sup-30min/log.jsonl")
    last_step = max(r.get("step", 0) for r in stopped)
    assert 1 <= last_step < 20000 and (main / "runs/sup-30min/checkpoint_last.pt").is_file()  # the budget stopped it
    metrics = json.loads((main / "runs/sup/eval/metrics.json").read_text())
    assert "epe" in {k.lower() for k in metrics}, sorted(metrics)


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
