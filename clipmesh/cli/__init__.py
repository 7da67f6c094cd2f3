"""The engine's commands (``python -m clipmesh <command>``): each module adds its subparser
with ``add_parser(subparsers)`` and runs through ``run(args) -> exit code``."""
