"""File formats: HDF5 value/policy tables (:mod:`.tables`, sealed by :mod:`.seal`), the sparse-matrix export (:mod:`.csr`)."""
