"""`python -m gyrojax ...`: the same command line as the `gyrojax` script."""

import sys

from .cli import main

sys.exit(main())
