"""Test-suite configuration: property tests are derandomized so that every run is the same."""

from hypothesis import settings

settings.register_profile("lineslam", derandomize=True, deadline=None)
settings.load_profile("lineslam")
