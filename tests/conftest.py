"""Test-wide settings: hypothesis runs derandomized (the same examples every run)."""

from hypothesis import settings

settings.register_profile("deterministic", derandomize=True, max_examples=200, deadline=None,
                          print_blob=True)
settings.load_profile("deterministic")
