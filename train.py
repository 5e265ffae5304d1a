"""Train PPO on FlexLink-v0, then evaluate it against the baselines: `python train.py --help`.

A thin script over `agents.cli` (the parser and `main` live in the package, so that an installed
package trains and sweeps without this file): `python -m agents.cli` is the same command.
"""

import sys

from agents.cli import main

if __name__ == "__main__":
    sys.exit(main())
