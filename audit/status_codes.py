"""Exit codes of the ``audit`` command (one place, as in pip)."""

SUCCESS = 0
#: The gate ran and a ``fail`` rule broke (or a ``warn`` rule under ``--strict``).
GATE_FAILED = 1
#: Bad usage or bad input: a missing file, a corrupt image, an unknown metric.
INPUT_ERROR = 2
#: The tool itself crashed; a bug to report.
UNKNOWN_ERROR = 3
#: The audit finished and is on disk, but logging it to MLflow (``--mlflow``) failed.
TRACKING_FAILED = 4
#: Interrupted by the user (Ctrl-C).
INTERRUPTED = 130
#: Terminated by SIGTERM (128 + 15; SIGHUP gives 129), after removing what it had staged.
TERMINATED = 143
