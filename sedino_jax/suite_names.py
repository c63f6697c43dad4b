"""The suites' names, written out without importing jax so that the commands' parsers (`sedino --help`) can
list them: `sim.tasks.SUITES` and `sim.libero.LIBERO_SUITES`, and every suite a `--suite` takes
(`policies.collect.SUITE_CHOICES`); tests/test_imports.py checks that they agree with those."""

from __future__ import annotations

HAND_WRITTEN = ("spatial", "object", "goal", "long")
LIBERO = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
ENV_SUITES = HAND_WRITTEN + LIBERO
SUITE_CHOICES = (*ENV_SUITES, "all")  # "all": the hand-written four
