"""SADA micro-vibration co-simulation platform.

Layers (docs/architecture.md section 2): :mod:`cosim.fmi` (FMU archives, descriptions, units),
:mod:`cosim.model` (scenario, ports and bonds, system), :mod:`cosim.engine` (execution, algorithms,
observers), :mod:`cosim.analysis` (results, spectra, verdicts, figures), clients :mod:`cosim.doe`,
:mod:`cosim.correlation`, :mod:`cosim.testbench`, :mod:`cosim.interop`, and :mod:`cosim.cli`.
"""

__version__ = "0.1.0"
