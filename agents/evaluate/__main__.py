"""python -m agents.evaluate RUN_DIR --out DIR: see `agents.evaluate`."""

import sys

from . import main

if __name__ == "__main__":  # the batch solves spawn workers that import this module again
    sys.exit(main())
