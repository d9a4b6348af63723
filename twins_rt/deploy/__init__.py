"""Deployment: profiles (TOML -> :class:`DeployProfile`), the fast inference path, tuning."""

from twins_rt.deploy.engine import InferenceEngine, build_model, load_weights
from twins_rt.deploy.profile import DeployProfile, ProfileError, load_profile, profile_from_dict

__all__ = ["InferenceEngine", "build_model", "load_weights", "DeployProfile", "ProfileError", "load_profile", "profile_from_dict"]
