"""The ``jaxslam`` command. One module per subcommand in this package, each thin.

A subcommand module defines ``register(subparsers)`` which adds its parser and sets
``func=run`` (``run(args) -> int``). :mod:`jaxslam.cli.main` discovers the modules, so adding a
subcommand means adding one file.
"""
