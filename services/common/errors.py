"""Errors every `dmpc` subcommand shares."""


class UsageError(Exception):
    """Bad user input: `dmpc` reports it as one line on stderr and exits with code 2."""
