"""The package's version, in a base module of its own so that low layers (owner markers) can name it
without importing the `sedino_jax` facade."""

__version__ = "0.1.0"
