"""One module per ``rig`` subcommand, each with ``add_subparser(subparsers)``; modules named
``_*`` (``_lockstep``) hold helpers the subcommands share and are not subcommands."""
