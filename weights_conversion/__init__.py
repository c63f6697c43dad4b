"""Turn PyTorch checkpoints (Hugging Face, facebookresearch, OpenAI/open_clip) into Orbax checkpoints."""
