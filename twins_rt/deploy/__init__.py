"""Deployment: profiles (TOML -> :class:`DeployProfile`), the fast inference path, tuning.

The engine's names (:class:`InferenceEngine`, :func:`build_model`, :func:`load_weights`) are
imported at first use: the engine imports the model and timm (and timm torchvision and
dynamo), which a process that only reads profiles or loads an AOT package
(:mod:`twins_rt.deploy.aot_package`) does not need at start-up.
"""

from twins_rt.deploy.profile import DeployProfile, ProfileError, load_profile, profile_from_dict

_ENGINE = ("InferenceEngine", "build_model", "load_weights")


def __getattr__(name: str):
    if name in _ENGINE:
        from twins_rt.deploy import engine

        return getattr(engine, name)
    raise AttributeError(f"module 'twins_rt.deploy' has no attribute {name!r}")


__all__ = ["InferenceEngine", "build_model", "load_weights", "DeployProfile", "ProfileError", "load_profile", "profile_from_dict"]
