"""Errors a user can cause and fix. The CLI prints them as one clean message, never a traceback."""

from __future__ import annotations


class SedinoError(Exception):
    """Bad input from the user: a wrong path, shape, size, option or file. Message says what was expected."""


class ConversionError(SedinoError):
    """A checkpoint does not fit the architecture it claims to be (missing/unexpected/mis-shaped tensors)."""


class ImageError(SedinoError):
    """An image that cannot be decoded, or whose size or channel count is not what the model takes."""
