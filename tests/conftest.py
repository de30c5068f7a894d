"""Test-suite settings: hypothesis runs the same examples every time (CI must not flake)."""

from hypothesis import settings

settings.register_profile("repeatable", derandomize=True, print_blob=True)
settings.load_profile("repeatable")
