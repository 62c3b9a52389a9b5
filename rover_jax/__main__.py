"""`python -m rover_jax ...` is the `rover-jax` command line."""

import sys

from .cli import main

sys.exit(main())
