"""python -m agents.evaluate RUN_DIR --out DIR: see `agents.evaluate`."""

import sys

from . import main

sys.exit(main())
