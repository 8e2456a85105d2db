"""File formats: HDF5 value/policy tables (:mod:`.tables`, sealed by :mod:`.seal`), the CSR export (:mod:`.csr`)."""
