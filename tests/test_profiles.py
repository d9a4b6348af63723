"""Deployment profiles: every shipped profile loads; bad keys and values name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from twins_rt.deploy import DeployProfile, ProfileError, load_profile, profile_from_dict

PROFILES = sorted((Path(__file__).resolve().parents[1] / "profiles").glob("*.toml"))


def test_the_paper_setups_are_shipped():
    names = {p.stem for p in PROFILES}
    assert {"tiny-640x320", "small-640x320", "base-640x320", "large-640x320", "kitti-1248x384",
            "cityscapes-2048x1024-instance-flow", "cpu-tiny"} <= names


@pytest.mark.parametrize("path", PROFILES, ids=[p.stem for p in PROFILES])
def test_shipped_profile_loads_and_round_trips(path, tmp_path):
    prof = load_profile(path)
    assert prof.name == path.stem
    again = tmp_path / "p.toml"
    again.write_text(prof.to_toml())
    assert load_profile(again) == prof


@pytest.mark.parametrize("data,key", [
    ({"name": "x", "backbone": "huge"}, "backbone"),
    ({"name": "x", "size": [640, 300]}, "size"),
    ({"name": "x", "size": [640]}, "size"),
    ({"name": "x", "batch": 0}, "batch"),
    ({"name": "x", "iters": True}, "iters"),
    ({"name": "x", "precision": "int8"}, "precision"),
    ({"name": "x", "cuda_graph": "yes"}, "cuda_graph"),
    ({"name": "x", "compile_freezing": 1}, "compile_freezing"),
    ({"name": "x", "compile_freezing": True}, "compile_freezing"),  # needs compile = true
    ({"name": "x", "compile_regions": "no"}, "compile_regions"),
    ({"name": "x", "compile_regions": True}, "compile_regions"),  # needs compile = true
    ({"name": "x", "backends": {"corr_volume": "cuda"}}, "backends.corr_volume"),
    ({"name": "x", "backends": {"conv": "warp"}}, "backends.conv"),
    ({"name": "x", "device": "cpu", "cuda_graph": True}, "cuda_graph"),
    ({"name": "x", "cuda_graph": True, "backends": {"linear_attention": "opencl"}}, "backends.linear_attention"),
    ({"name": ""}, "name"),
])
def test_bad_value_names_the_key(data, key):
    with pytest.raises(ProfileError, match=f"'{key}'"):
        profile_from_dict(data)


def test_unknown_key_is_refused(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('name = "x"\nbackbone = "tiny"\nfused_lokup = true\n')
    with pytest.raises(ProfileError, match="fused_lokup"):
        load_profile(p)


def test_invalid_toml_and_missing_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("name = \n")
    with pytest.raises(ProfileError, match="not valid TOML"):
        load_profile(p)
    with pytest.raises(FileNotFoundError):
        load_profile(tmp_path / "nope.toml")


def test_replace_validates():
    with pytest.raises(ProfileError, match="'compile_freezing'"):
        DeployProfile(name="x", compile_freezing=True)  # built directly: the same rule as from a file
    prof = DeployProfile(name="x")
    assert prof.replace(precision="bf16").precision == "bf16"
    with pytest.raises(ProfileError, match="precision"):
        prof.replace(precision="fp8")


# ------------------------------------------------------------------ shipped profiles by name

def test_a_shipped_profile_resolves_by_name_and_a_path_wins(tmp_path, monkeypatch):
    from twins_rt.deploy.profile import resolve_profile, shipped_profiles

    shipped = shipped_profiles()
    assert resolve_profile("tiny-640x320") == shipped["tiny-640x320"]
    assert resolve_profile("cpu-tiny.toml") == shipped["cpu-tiny"]
    assert load_profile("cpu-tiny").device == "cpu"
    local = tmp_path / "cpu-tiny"  # a file of that name in the working folder is what the user means
    local.write_text(DeployProfile(name="mine", size=(128, 64), device="cpu").to_toml())
    monkeypatch.chdir(tmp_path)
    assert load_profile("cpu-tiny").name == "mine"


def test_an_unknown_profile_name_is_one_line_listing_the_shipped_names(capsys):
    from twins_rt.cli import main
    from twins_rt.deploy.profile import resolve_profile, shipped_profiles

    with pytest.raises(FileNotFoundError) as info:
        resolve_profile("tiny-64x32")
    msg = str(info.value)
    assert "\n" not in msg and "'tiny-64x32'" in msg and all(name in msg for name in shipped_profiles())
    with pytest.raises(FileNotFoundError, match="neither a file"):
        resolve_profile("profiles/tiny-640x320-missing.toml")
    assert main(["profile", "tiny-64x32"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "shipped profiles: base-640x320" in err[0]


def test_profile_list_names_the_shipped_profiles(capsys):
    from twins_rt.cli import main

    assert main(["profile", "--list"]) == 0
    names = [line.split("\t")[0] for line in capsys.readouterr().out.splitlines()]
    assert names == [p.stem for p in PROFILES]


def test_the_package_ships_the_top_level_profiles_folder():
    """pyproject.toml maps ``twins_rt.profiles`` to ``profiles/`` with every ``*.toml`` as its
    data, and setup.py lists the package, so an install holds the same files the clone
    does; from the clone, the shipped profiles are the top-level folder's."""
    import tomllib

    from twins_rt.deploy.profile import shipped_profiles

    root = Path(__file__).resolve().parents[1]
    config = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert config["package-dir"]["twins_rt.profiles"] == "profiles"
    assert config["package-data"]["twins_rt.profiles"] == ["*.toml"]
    assert '"twins_rt.profiles"' in (root / "setup.py").read_text()
    assert {n: p.read_bytes() for n, p in shipped_profiles().items()} == {p.stem: p.read_bytes() for p in PROFILES}
    assert not list((root / "profiles").glob("*/")), "profiles/ sub-folders would not ship with *.toml"
