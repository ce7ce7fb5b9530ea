"""``python -m condt.cli ...``: the core's commands (train, presets, data, sweep); the `condt`
command adds `serve` and `demo` to them (``python -m lab``)."""

import sys

from condt.cli import main

sys.exit(main())
