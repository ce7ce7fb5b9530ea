"""``python -m lab ...``: the same as the `condt` command."""

import sys

from lab.cli import main

sys.exit(main())
