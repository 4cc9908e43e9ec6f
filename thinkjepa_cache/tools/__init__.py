"""Tools over a finished store: info, inspect, verify, audit, upgrade."""
