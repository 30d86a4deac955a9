"""Design of experiments: sweeps of a scenario over parameters, sensitivity, margins."""
