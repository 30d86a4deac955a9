"""Test bench: records in the measured format, for the correlation loop and its benchmark.

Two generators, so that the loop meets both cases a test engineer meets:

- :func:`make_record` (``model_records``): the platform's own co-simulation model (FMUs) with
  undeclared effects switched on -- the case where the model form is exactly right;
- :func:`emulate_record` (``emulator``): a monolithic "hardware emulator", independent of the
  FMUs, whose modelling choices differ wherever the datasheet leaves room (friction laws and
  their regularisation, DAC convention, damping law, anti-alias filter, integrator and rate) --
  the case of real hardware, which is never our model.
"""

from cosim.testbench.emulator import EmulatedFacility, ModellingChoices, emulate, emulate_record
from cosim.testbench.model_records import Facility, TestPoint, make_record

__all__ = ["EmulatedFacility", "Facility", "ModellingChoices", "TestPoint", "emulate", "emulate_record",
           "make_record"]
