"""Interoperability: SSP import/export, composite FMU, the Python shim, the Ecos engine launcher."""
