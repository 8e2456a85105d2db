"""The backups the one GPI loop (:mod:`gpi_jax.dp.gpi`) is given: one module per problem kind.

:mod:`~gpi_jax.dp.backups.tracking` (the structured error-grid backup of the tracking problem) and
:mod:`~gpi_jax.dp.backups.grid` (a :class:`~gpi_jax.dp.grid_mdp.GridMDP`, stored or matrix-free, and
an explicit ``(R, Q)`` through the stored form); the protocol is :mod:`gpi_jax.dp.backup`.
"""
