"""`python -m condt.models.fast`: what the fast path gets on this CPU (the capability probe).

A module of its own, because `python -m condt.models.fast.capability` would run a second copy of
a module that importing the package has already loaded (runpy warns about it)."""

import sys

from condt.models.fast.capability import main

sys.exit(main())
