"""What every long-running service shares: the Zenoh node loop, typed settings, the process environment, errors, run folders.

    python -m services.agent --help      # a service: settings.run_cli parses its flags, node.Node runs its loop

- `node.py`: `Node`, the base of every service on the bus (callbacks only queue; one `wait` loop handles events);
- `settings.py`: `ConnectionSettings` (flags and DMPC_* variables) and the Zenoh session they open;
- `environment.py`: `configure_core`, the process environment handed to the pure core once per entry point;
- `errors.py`: `UsageError`, bad input reported as one line and exit code 2;
- `runs.py`: run folders (summary.json, trajectory.csv) and `dmpc simulate`, which writes them.

Why a subpackage of services/: these modules run against the outside world (Zenoh, the environment, files) as
the services do, so they belong under services/; in a folder of their own, every other folder of services/ is one
process, with the same files (config.py, main.py, __main__.py). The operator commands (commands/), the offline
training (training/) and the tools (tools/) build on this package too; it imports only dmpc/, schemas/ and itself.
"""
