"""sedino-jax train entry points."""
