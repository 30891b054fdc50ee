"""One module per method family; ``algos.registry`` lists every method of every table."""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before torchrl imports mujoco (see bench/__init__.py)
