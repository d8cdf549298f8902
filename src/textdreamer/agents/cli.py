"""Subcommands of this area (registered by textdreamer.cli)."""


def register(sub) -> None:
    """Add this area's subcommands to the top-level subparsers."""
