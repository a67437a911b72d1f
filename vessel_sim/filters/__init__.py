"""Local filters (one documented predict/update contract, variants behind it)."""
