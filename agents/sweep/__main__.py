"""python -m agents.sweep: see `agents.sweep.cli`."""

import sys

from .cli import main

sys.exit(main())
