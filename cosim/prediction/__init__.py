"""Flight prediction from breadboard correlations: ``cosim predict CORRELATION_DIR --flight FLIGHT.toml -o DIR``
(docs/prediction.md).

One module per concern:

- :mod:`.carry` -- what the correlations identified on the hardware and the flight carries (parameter
  updates, added effects), what stays on the breadboard (operating point, dummy, facility), how
  several correlations combine;
- :mod:`.flight_file` -- ``flight_scenario.toml``: the flight scenario with the carried values;
- :mod:`.uncertainty` -- the uncertain factors (datasheet spreads, correlation intervals, friction-law
  alternatives) and their Latin-hypercube samples;
- :mod:`.bands` -- median and 5-95 % range of band levels and lines, the verdict at the 95 % level;
- :mod:`.report`, :mod:`.figures` -- ``prediction.json``, ``prediction.md``, ``samples.json``, figures;
- :mod:`.run` -- :func:`predict` with :class:`PredictOptions`.
"""

from __future__ import annotations

from cosim.prediction.bands import band_statistics, line_statistics, percentiles, verdict_95
from cosim.prediction.carry import Carried, Carry, NotCarried, carry_to_flight, read_correlation
from cosim.prediction.run import DEFAULT_SAMPLES, PredictOptions, predict, prepare, write_scenario
from cosim.prediction.uncertainty import Factor, draw, uncertain_factors

__all__ = ["Carried", "Carry", "DEFAULT_SAMPLES", "Factor", "NotCarried", "PredictOptions", "band_statistics",
           "carry_to_flight", "draw", "line_statistics", "percentiles", "predict", "prepare", "read_correlation",
           "uncertain_factors", "verdict_95", "write_scenario"]
