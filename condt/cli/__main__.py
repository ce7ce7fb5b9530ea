"""``python -m condt.cli ...``: the same as the `condt` command."""

import sys

from condt.cli import main

sys.exit(main())
