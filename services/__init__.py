"""The long-running processes of a swarm, one folder each: agent, simulator, metrics, codec_server, codec_trainer, router.

    python -m services.agent --help      # or `dmpc agent --help`: every folder runs as `python -m services.<name>`

Every folder has the same files: config.py (its settings), main.py (the process: `cli(argv)`, what `dmpc <name>`
runs) and __main__.py; more only where a part stands on its own (the agent's inbox, the codec server's store, the
codec trainer's dataset). What they share is services/common/. A service imports neither the operator commands
(commands/) nor tools/, and only the codec trainer imports the offline training (training/): tests/test_layout.py.
"""
