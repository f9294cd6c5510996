"""The metrics service: `dmpc metrics` or `python -m services.metrics` (see main.py)."""
