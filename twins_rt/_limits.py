"""Limits shared by the model, its configs and the CLI, in a module that imports nothing.

The CLI's argument modules build their parsers without importing torch or the ops
(``twins-rt --help`` stays instant), so a constant they share with the model lives here
rather than in ``twins_rt.models`` or ``twins_rt.deploy``.
"""

#: fewest refinement iterations a forward takes: the uncertainty head learns from pairwise
#: differences of the iterative predictions (paper Sect. III-C), so one prediction is not enough
MIN_ITERS = 2
