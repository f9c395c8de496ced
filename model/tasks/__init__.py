"""The command-line tasks (train, evaluate, crossval, bench, data-report), thin over the
library modules they call: ``python -m model TASK``."""
