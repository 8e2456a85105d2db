"""``python -m gpi_jax.solve``: the solve command line (:mod:`gpi_jax.cli.solve`)."""

import sys

from gpi_jax.cli.solve import main

if __name__ == "__main__":
    sys.exit(main())
