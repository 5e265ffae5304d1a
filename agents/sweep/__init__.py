"""Multi-seed PPO sweeps (and hyperparameter searches) on Ray Tune, with rliable statistics.

`python -m agents.sweep --help` tells the whole command (its docstring: `agents.sweep.cli`). The
package is split by job: `cli` (the command line and the Tune run), `trial` (one seed trained and
evaluated as train.py would, the search space), `statistics` (IQM and its bootstrap interval per
metric), `report` (sweep.md, sweep_curves.png, search.json/.md).
"""

from .cli import DEFAULT_CPUS_PER_TRIAL, SWEEP_ARGS_FILE, TUNE_NAME, build_parser, main, split_argv  # noqa: F401
from .report import markdown_report, write_search_reports, write_sweep_reports  # noqa: F401
from .statistics import CONTROLLER, aggregate, iqm_interval, seed_entry  # noqa: F401
from .trial import decode_sample, flat_metrics, load_search_space, run_state, run_trial, tune_space  # noqa: F401
