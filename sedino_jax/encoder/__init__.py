"""The SeDINO encoder: CLIP-text -> DINOv2 aligner, per-head selection, instruction tags, segmentation."""
