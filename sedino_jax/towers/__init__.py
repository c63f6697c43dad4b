"""Image and text towers (DINOv2, CLIP) as pure Flax functions of (params, inputs)."""
