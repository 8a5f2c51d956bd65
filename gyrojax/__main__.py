"""`python -m gyrojax ...`: the same command line as the `gyrojax` script."""

import sys

from ._cli import main

sys.exit(main())
