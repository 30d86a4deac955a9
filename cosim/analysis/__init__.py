"""Analysis layer: records, results files, spectra, requirement reports, figures, motorization margins."""
