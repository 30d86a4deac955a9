"""Verification: the monolithic reference model the co-simulation is checked against."""
