"""``python -m cec.compare``: the closed-loop comparison command line (:mod:`gpi_jax.cli.compare`)."""

import sys

from gpi_jax.cli.compare import main

if __name__ == "__main__":
    sys.exit(main())
