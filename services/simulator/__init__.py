"""The plant simulator service: `dmpc simulator` or `python -m services.simulator` (see main.py)."""
