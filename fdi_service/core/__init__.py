"""Pure numerics of fleet-fdi (numpy/scipy only): fusion, TS-ARMAX surrogate, LSA tests.

Nothing here knows of Zenoh, FastAPI, SQLite or pydantic: arrays in, results out.
"""
