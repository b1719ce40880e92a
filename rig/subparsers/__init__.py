"""One module per ``rig`` subcommand, each with ``add_subparser(subparsers)``."""
