"""``python -m flappy_dist`` and the ``flappy-dist`` command (pyproject.toml)."""

import sys


def run() -> int:
    try:
        from flappy_dist.cli import main
    except KeyboardInterrupt:  # Ctrl-C while it was still loading: no traceback
        print("interrupted", file=sys.stderr)
        return 130
    return main()


if __name__ == "__main__":
    sys.exit(run())
