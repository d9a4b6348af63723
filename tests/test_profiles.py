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
