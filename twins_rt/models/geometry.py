"""Geometric vision stream (RAFT-Stereo on ``twins_rt.ops``): the names of its four modules in one place.

The stream is split along RAFT-Stereo's own seams, each module with the decisions it makes:

- :mod:`twins_rt.models.corr`: the correlation block (volume + pyramid + lookup, or fused);
- :mod:`twins_rt.models.update`: the update block (motion encoder, ConvGRUs, heads);
- :mod:`twins_rt.models.extractor`: feature alignment (Eq. 2) and RAFT-Stereo's encoders;
- :mod:`twins_rt.models.refinement`: the refinement loop and convex upsampling.

This module re-exports their names, so ``from twins_rt.models.geometry import ...`` keeps
working; new code imports from the module that defines the name.
"""

from __future__ import annotations

from twins_rt._state import upgrade_state_dict
from twins_rt.models.corr import CorrBlock
from twins_rt.models.extractor import ContextEncoder, ConvAlign, FeatureEncoder, ResidualBlock
from twins_rt.models.refinement import (IterativeRefinement, convex_upsample, loop_dtype, shallow_copy,
                                        straight_through_clamp_min0)
from twins_rt.models.update import ConvGRU, MotionEncoder, UpdateBlock

__all__ = ["CorrBlock", "ContextEncoder", "ConvAlign", "FeatureEncoder", "ResidualBlock", "IterativeRefinement",
           "convex_upsample", "loop_dtype", "shallow_copy", "straight_through_clamp_min0", "ConvGRU",
           "MotionEncoder", "UpdateBlock", "upgrade_state_dict"]
