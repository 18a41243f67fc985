"""``python -m invaders``."""

import sys

from invaders.cli import main

sys.exit(main())
