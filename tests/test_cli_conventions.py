"""Decision D-43: one set of conventions across the ``twins-rt`` commands.

- every flag of every command has a help string, and it states the default (argparse's
  ``(default: X)`` or the text's own "default ..."), switches and required flags aside;
- sizes are ``WIDTHxHEIGHT`` everywhere, parsed by ``twins_rt.commands._args.parse_wxh`` with
  one-line errors; ``train --crop WxH`` (the old ``--crop H W`` warns once and still works);
- ``--batch-size`` everywhere (``profile --batch`` is a hidden alias);
- ``twins-rt models`` lists backbones (timm names, parameter counts on the meta device) and
  the geometry x parsing variants, as a table or ``--json``.
"""

from __future__ import annotations

import argparse
import json

import pytest

from twins_rt import cli
from twins_rt.commands._args import parse_wxh


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser, _ = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def _flags(p: argparse.ArgumentParser):
    for action in p._actions:
        if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS:
            continue  # -h, and hidden aliases (profile --batch)
        yield action


SWITCHES = (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._StoreConstAction)


@pytest.mark.parametrize("command", sorted(_subparsers()))
def test_every_flag_has_help_with_its_default(command: str) -> None:
    p = _subparsers()[command]
    formatter = p._get_formatter()
    assert isinstance(formatter, cli.HelpFormatter)
    missing, no_default = [], []
    for action in _flags(p):
        name = "/".join(action.option_strings) or action.dest
        if not (action.help or "").strip():
            missing.append(name)
            continue
        if not action.option_strings or action.required or isinstance(action, SWITCHES):
            continue
        if "default" not in formatter._get_help_string(action):  # argparse's "(default: %(default)s)" or the text's
            no_default.append(name)
    assert not missing, f"twins-rt {command}: flags without help: {missing}"
    assert not no_default, f"twins-rt {command}: help that does not state the default: {no_default}"


def test_help_runs_for_every_command(capsys) -> None:
    for command in _subparsers():
        assert cli.main([command, "--help"]) == 0
        assert f"twins-rt {command}" in capsys.readouterr().out, command


@pytest.mark.parametrize("text, want", [("640x320", (640, 320)), ("64X32", (64, 32)), (" 1x2 ", (1, 2))])
def test_parse_wxh(text, want) -> None:
    assert parse_wxh(text) == want


@pytest.mark.parametrize("text", ["640", "640x", "x320", "640,320", "axb", "640x320x3", "0x320", "-640x320", ""])
def test_parse_wxh_errors(text) -> None:
    with pytest.raises(ValueError) as exc:
        parse_wxh(text, flag="--size")
    msg = str(exc.value)
    assert msg.startswith("--size: expected WIDTHxHEIGHT") and "640x320" in msg and repr(text) in msg
    assert "\n" not in msg


def _err(argv, capsys) -> tuple[int, list[str]]:
    capsys.readouterr()
    rc = cli.main(argv)
    return rc, [line for line in capsys.readouterr().err.splitlines() if line.strip()]


@pytest.mark.parametrize("argv, needle", [
    (["infer", "--target", "a.png", "--size", "640"], "argument --size: expected WIDTHxHEIGHT such as 640x320, got '640'"),
    (["profile", "--backbones", "atto", "--size", "64,32"], "argument --size: expected WIDTHxHEIGHT"),
    (["profile", "--backbones", "atto", "--sizes", "320x160,960"], "argument --sizes: expected WIDTHxHEIGHT"),
    (["profile", "--backbones", "atto", "--batch-sizes", "4,x"], "argument --batch-sizes: expected comma-separated"),
    (["train", "--crop", "512"], "argument --crop: expected WIDTHxHEIGHT such as 640x320, got '512'"),
    (["train", "--crop", "64x33"], "argument --crop: expected WIDTHxHEIGHT, positive multiples of 32"),
    (["train", "--crop", "1", "2", "3"], "argument --crop: expected WIDTHxHEIGHT"),
])
def test_size_errors_are_one_line(argv, needle, capsys) -> None:
    rc, lines = _err(argv, capsys)
    assert rc == 2 and len(lines) == 1, lines
    assert lines[0].startswith(f"twins-rt {argv[0]}: error: ") and needle in lines[0], lines[0]


def test_train_crop_wxh_and_deprecated_h_w(capsys) -> None:
    from twins_rt.commands.train import build_config

    parser, _ = cli.build_parser()
    args = parser.parse_args(["train", "--crop", "512x256"])
    assert build_config(args).crop == (256, 512)  # TrainConfig.crop stays (H, W)
    assert capsys.readouterr().err == ""
    args = parser.parse_args(["train", "--crop", "256", "512"])
    err = capsys.readouterr().err.strip().splitlines()
    assert build_config(args).crop == (256, 512)
    assert err == ["twins-rt train: warning: --crop H W is deprecated and goes away in the next release; "
                   "use --crop 512x256 (WIDTHxHEIGHT)"]


def test_profile_batch_size_and_hidden_alias(capsys) -> None:
    parser, _ = cli.build_parser()
    assert parser.parse_args(["profile", "--batch-size", "3"]).batch_size == 3
    assert parser.parse_args(["profile", "--batch", "5"]).batch_size == 5  # hidden alias
    assert parser.parse_args(["profile"]).batch_size == 1
    assert parser.parse_args(["profile", "--batch-sizes", "4,8"]).batch_sizes == (4, 8)
    assert parser.parse_args(["profile", "--batches", "2"]).batch_sizes == (2,)  # hidden alias
    assert cli.main(["profile", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--batch-size" in out and "--batch " not in out and "--batches" not in out


def test_models_table_and_json(capsys) -> None:
    from twins_rt.models import ALL_BACKBONES, count_model_parameters

    assert cli.main(["models", "--json", "--backbones", "atto,tiny"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert [b["name"] for b in d["backbones"]] == ["atto", "tiny"]
    tiny = d["backbones"][1]
    assert tiny["timm_name"] == ALL_BACKBONES["tiny"][0] == "convnext_tiny" and tiny["in_paper"]
    assert tiny["paper_params_m"] == 67.77 and not d["backbones"][0]["in_paper"]
    assert {(v["geometry"], v["parsing"]) for v in d["variants"]} == {
        ("stereo", "semantic"), ("stereo", "instance"), ("flow", "semantic"), ("flow", "instance")}
    want = count_model_parameters("atto", geometry="flow", parsing="instance", num_classes=19)["total"]
    assert d["backbones"][0]["params"]["flow-instance"] == want
    assert cli.main(["models", "--backbones", "atto"]) == 0
    out = capsys.readouterr().out
    assert "convnext_atto" in out and "stereo-semantic" in out and f"{want / 1e6:.2f}" in out


def test_models_all_names_without_counts(capsys) -> None:
    from twins_rt.models import ALL_BACKBONES

    assert cli.main(["models", "--names"]) == 0  # what --backbone accepts, one a line, like timm.list_models()
    assert capsys.readouterr().out.split() == list(ALL_BACKBONES)
    rc, lines = _err(["models", "--backbones", "huge"], capsys)
    assert rc == 2 and len(lines) == 1 and "--backbones: unknown backbone(s) ['huge']" in lines[0], lines


# ----------------------------------------------------------------------------- one spelling per name
def test_check_takes_canonical_precisions_and_the_torch_names(monkeypatch, capsys) -> None:
    """``check --precisions fp16,bf16`` (canonical), the old ``--dtypes`` and torch's names all
    ask verify for the same dtypes; anything else is a one-line error naming the accepted ones."""
    import torch

    from twins_rt import verify

    asked = []
    monkeypatch.setattr(verify, "run_matrix", lambda **kw: asked.append(kw["dtypes"]) or [])
    monkeypatch.setattr(verify, "format_table", lambda rows: "")
    for flags in (["--precisions", "fp16,bf16"], ["--dtypes", "float16,bfloat16"], ["--precisions", "fp16,bfloat16"]):
        assert cli.main(["check", "--devices", "cpu", *flags]) == 2  # no rows (run_matrix stubbed): the empty-selection error
    assert asked == [{"cpu": (torch.float16, torch.bfloat16)}] * 3
    rc, lines = _err(["check", "--devices", "cpu", "--dtypes", "half"], capsys)
    assert rc == 2 and len(lines) == 1 and "--precisions: expected one of fp32, fp64, fp16, bf16" in lines[0], lines


def test_canonical_precision_maps_torch_names_and_refuses_others() -> None:
    from twins_rt._names import PRECISIONS, canonical_precision

    assert [canonical_precision(n, what="x") for n in ("float32", "fp16", "bfloat16", "float64")] == \
        ["fp32", "fp16", "bf16", "fp64"]
    assert canonical_precision("float16", what="x", allowed=PRECISIONS) == "fp16"
    with pytest.raises(ValueError, match=r"^precision: expected one of fp32, fp16, bf16 \(or torch's float32"):
        canonical_precision("fp64", what="precision", allowed=PRECISIONS)


def test_geometry_kinds_and_backbones_come_from_one_place() -> None:
    from twins_rt._names import GEOMETRIES, PRECISIONS
    from twins_rt.data._io import check_task
    from twins_rt.deploy import profile
    from twins_rt.models import config

    assert config.GEOMETRIES is GEOMETRIES == ("stereo", "flow")
    assert profile.BACKBONES == tuple(config.ALL_BACKBONES) and set(config.BACKBONES) < set(profile.BACKBONES)
    subs = _subparsers()
    for command, flag, want in (("train", "--geometry", GEOMETRIES), ("params", "--geometry", GEOMETRIES),
                                ("profile", "--geometry", GEOMETRIES), ("profile", "--precision", PRECISIONS)):
        action = next(a for a in subs[command]._actions if flag in a.option_strings)
        assert tuple(action.choices) == want, (command, flag)
    with pytest.raises(ValueError, match="task: expected 'stereo' or 'flow', got 'depth'"):
        check_task("depth")


def test_check_lists_an_unusable_backend_and_fails_it_only_when_named(monkeypatch, capsys, tmp_path):
    """Decision D-49: a backend this machine cannot run is left out of the default matrix
    with its reason (exit 0 when the rest pass); named in --backends, its rows fail (exit 1)."""
    from twins_rt import cli
    from twins_rt.ops import _registry

    real = _registry._cached_probe
    monkeypatch.setattr(_registry, "_cached_probe",
                        lambda name, probe: "no usable OpenCL device: test machine" if name == "opencl"
                        else real(name, probe))
    out = tmp_path / "check.json"
    assert cli.main(["check", "--devices", "cpu", "--ops", "pairwise_sqdiff", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "not checked: backend 'opencl' is unavailable here: no usable OpenCL device: test machine" in text
    assert "| opencl |" not in text and "| warp |" in text
    assert json.loads(out.read_text())["unavailable"] == {"opencl": "no usable OpenCL device: test machine"}
    assert cli.main(["check", "--devices", "cpu", "--ops", "pairwise_sqdiff", "--backends", "opencl"]) == 1
    assert "FAIL: " in capsys.readouterr().out
