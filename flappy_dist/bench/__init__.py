"""Benchmarks behind ``flappy-dist bench``: figures measured side by side in one run."""
