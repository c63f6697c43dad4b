"""Errors a user can cause and fix. The CLI prints them as one clean message, never a traceback."""

from __future__ import annotations


class SedinoError(Exception):
    """Bad input from the user: a wrong path, shape, size, option or file. Message says what was expected."""


class ConversionError(SedinoError):
    """A checkpoint does not fit the architecture it claims to be (missing/unexpected/mis-shaped tensors)."""


class ImageError(SedinoError):
    """An image that cannot be decoded, or whose size or channel count is not what the model takes."""


class CheckpointError(SedinoError):
    """A checkpoint that cannot be written where asked, or that is missing, truncated, corrupt or edited."""


class OutputError(SedinoError):
    """An output path (--out, --json, --video ...) that cannot be written: read-only, a directory, full."""


class UnverifiedCheckpointWarning(UserWarning):
    """A checkpoint of the older format (no manifest) was loaded without verifying its contents."""
