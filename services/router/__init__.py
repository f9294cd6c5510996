"""The Zenoh router in a Python process: `dmpc router` or `python -m services.router` (see main.py)."""
