"""Three FlyingShapes stereo samples at 256x512: left, right, disparity (white: valid = False). Writes samples.png."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from twins_rt.data.scenes3d import FlyingShapes  # noqa: E402

ds = FlyingShapes(3, size=(256, 512))
fig, ax = plt.subplots(3, 3, figsize=(15, 7.5))
for i in range(3):
    s = ds[i]
    ax[i, 0].imshow(s["target"].permute(1, 2, 0))
    ax[i, 1].imshow(s["source"].permute(1, 2, 0))
    im = ax[i, 2].imshow(np.where(s["valid"][0], s["disparity"][0], np.nan), cmap="turbo", vmin=0, vmax=ds.dmax)
    fig.colorbar(im, ax=ax[i, 2], label="disparity px")
for a, t in zip(ax[0], ("left (target)", "right (source)", "disparity (white: occluded / out of frame)")):
    a.set_title(t)
for a in ax.ravel():
    a.set_xticks([]), a.set_yticks([])
plt.tight_layout()
plt.savefig(Path(__file__).parent / "samples.png", dpi=60)
