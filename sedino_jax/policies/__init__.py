"""Policies that act in the simulator from CLIP, DINOv2 or SeDINO features."""
