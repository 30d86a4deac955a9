"""Model layer: the scenario (TOML) and the system it defines (units, connections, bonds, checks)."""
