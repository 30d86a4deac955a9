"""SADA micro-vibration co-simulation platform.

Layers (docs/architecture.md section 2): :mod:`cosim.fmi.unit` (FMU wrappers), :mod:`cosim.model.system`
(graph and checks), :mod:`cosim.engine.master` (execution and algorithms), :mod:`cosim.analysis.results`,
:mod:`cosim.analysis.spectra` (micro-vibration post-processing), :mod:`cosim.cli`.
"""

__version__ = "0.1.0"
