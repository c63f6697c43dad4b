"""`python -m sedino_jax.cli`: the `sedino` command."""

import sys

from sedino_jax.cli import main

sys.exit(main())
