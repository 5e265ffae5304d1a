"""`python -m flexlink_gym.optimal`: see `flexlink_gym.optimal.cli.main`."""

from .cli import main

raise SystemExit(main())
