"""sedino-jax eval entry points."""
