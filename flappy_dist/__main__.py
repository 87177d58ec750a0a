import sys

from flappy_dist.cli import main

sys.exit(main())
