"""FMI layer: defensive archive extraction, the model-description reader, one unit class per FMI version."""
