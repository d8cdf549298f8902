"""The CLI's subcommands, one module per area (``register(subparsers)``); read by :mod:`textdreamer.cli`."""
