"""The ``flappy-dist`` command: main.py lists the commands, the other modules hold them, each
command's flags beside its code."""

from flappy_dist.cli.evaluation import SHIPPED_MODEL
from flappy_dist.cli.main import build_parser, main

__all__ = ["SHIPPED_MODEL", "build_parser", "main"]
