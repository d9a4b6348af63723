"""Limits shared by the model, its configs and the CLI, in a module that imports nothing.

The CLI's argument modules build their parsers without importing torch or the ops
(``twins-rt --help`` stays instant), so a constant they share with the model lives here
rather than in ``twins_rt.models`` or ``twins_rt.deploy``.
"""

#: fewest refinement iterations a forward takes: the uncertainty head learns from pairwise
#: differences of the iterative predictions (paper Sect. III-C), so one prediction is not enough
MIN_ITERS = 2

# Upper bounds, so a typo is refused in one line instead of running for hours or asking for
# 100 GB (decision D-48). Each is far above what the model is used at (12-32 iterations,
# 640x320 to KITTI's 1248x384, batches of 1-16).
#: most refinement iterations a forward takes
MAX_ITERS = 1000
#: widest or tallest model input, in pixels (a size, a training crop)
MAX_SIDE = 8192
#: largest batch of a profile or a training run
MAX_BATCH = 1024
#: most timed runs (or warm-up runs) a measurement takes
MAX_RUNS = 100_000
#: most pixels an image file may decode to (16384 x 8192)
MAX_IMAGE_PIXELS = 2**27
#: most parsing classes (label PNGs are 16-bit: no class id past 65535)
MAX_NUM_CLASSES = 65536
