"""Engine layer: the execution of a system (master algorithms, the native step loop)."""
