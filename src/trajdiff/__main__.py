"""`python -m trajdiff`: the same command line as `trajdiff` (solve, profile)."""

import sys

from trajdiff.cli import main

sys.exit(main())
