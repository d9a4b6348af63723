"""Package list for setuptools: ``twins_rt`` and its sub-packages, plus the top-level
``kernels/`` folder shipped as ``twins_rt.kernels`` and the top-level ``profiles/`` folder
shipped as ``twins_rt.profiles`` (see pyproject.toml's package-dir)."""

from setuptools import find_packages, setup

setup(packages=find_packages(include=["twins_rt", "twins_rt.*"]) + ["twins_rt.kernels", "twins_rt.kernels.warp",
                                                                     "twins_rt.profiles"])
