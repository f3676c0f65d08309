"""Test-wide settings: a hypothesis profile for mutation runs (docs/testing.md), chosen with
--hypothesis-profile=mutation: fewer examples, the same ones every run (a mutant's result does not change between
runs), and no shrinking (a planted bug is reported at its first failing example, not minutes later)."""

from hypothesis import Phase, settings

settings.register_profile(
    "mutation", max_examples=25, derandomize=True, deadline=None, database=None, phases=[Phase.explicit, Phase.generate]
)
