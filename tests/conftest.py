"""Test-wide settings: in CI the property and fuzz tests draw the same examples every run."""

from __future__ import annotations

import os

from hypothesis import settings

# CI: reproducible draws (a failure there is the same failure on a rerun), no example
# database; locally every run explores new examples
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI") == "true":
    settings.load_profile("ci")
