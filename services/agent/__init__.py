"""The DMPC agent service: `dmpc agent` or `python -m services.agent` (see services/agent/main.py)."""
