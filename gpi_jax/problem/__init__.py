"""Problem definition: world, reference, dynamics and cost (:mod:`.spec`), and checks of user input (:mod:`.inputs`).

Nothing here imports JAX: the CEC, the command lines' parsers and the simulator's scoring read it cheaply.
"""

from gpi_jax.problem.spec import *  # noqa: F403 - the package's face is the spec's public names
from gpi_jax.problem.spec import __all__  # noqa: F401
