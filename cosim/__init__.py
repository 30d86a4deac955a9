"""SADA micro-vibration co-simulation platform.

Layers (docs/architecture.md section 2): :mod:`cosim.units` (FMU wrappers), :mod:`cosim.system`
(graph and checks), :mod:`cosim.master` (execution and algorithms), :mod:`cosim.results`,
:mod:`cosim.analysis` (micro-vibration post-processing), :mod:`cosim.cli`.
"""

__version__ = "0.1.0"
