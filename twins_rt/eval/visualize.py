"""Pictures of the model's outputs: moved to :mod:`twins_rt.imaging` (``deploy`` draws them
too, and ``deploy`` does not import ``eval``); the public names stay importable from here."""

from __future__ import annotations

from twins_rt.imaging import (CITYSCAPES_PALETTE, add_colorbar, attach_panel, class_name, colorbar_panel,
                              default_class_names, disparity_to_color, flow_legend, flow_to_color, image_to_uint8,
                              instance_overlay, legend_panel, mask_to_image, palette, robust_range,
                              segmentation_overlay, uncertainty_to_color, write_png)

__all__ = ["CITYSCAPES_PALETTE", "add_colorbar", "attach_panel", "class_name", "colorbar_panel", "default_class_names",
           "disparity_to_color", "flow_legend", "flow_to_color", "image_to_uint8", "instance_overlay", "legend_panel",
           "mask_to_image", "palette", "robust_range", "segmentation_overlay", "uncertainty_to_color", "write_png"]
