"""Test-wide settings: a hypothesis profile for mutation runs (docs/testing.md), chosen with
--hypothesis-profile=mutation: fewer examples, and the same ones every run so a mutant's result does not change
between runs."""

from hypothesis import settings

settings.register_profile("mutation", max_examples=25, derandomize=True, deadline=None)
