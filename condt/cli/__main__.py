"""``python -m condt.cli ...``: the core's commands (train, presets, data); the `condt`
command adds `serve`, `demo` and `sweep` to them (``python -m lab``)."""

import sys

from condt.cli import main

sys.exit(main())
