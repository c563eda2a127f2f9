"""Fixtures of the CLI's test files."""

from runtime_helpers import videos  # noqa: F401  (a fixture: serve on video files)
