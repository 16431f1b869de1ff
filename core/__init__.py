"""touchreg estimator core: pure numpy/scipy/trimesh, no I/O."""
