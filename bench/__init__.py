"""gcrl-bench: everything shared by the methods (datasets, replay, envs, evaluation, training, runner, reports)."""
import logging as _logging
import warnings as _warnings

_logging.getLogger("torchrl").setLevel(_logging.WARNING)
_warnings.filterwarnings("ignore", message=".*wasn't part of the annotations.*")
_warnings.filterwarnings("ignore", message=".*author_email.*")
