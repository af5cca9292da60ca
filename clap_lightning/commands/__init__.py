"""The CLI's plain-function commands (``python -m clap_lightning <command>``), one thin file each.

Each file holds one function whose signature and docstring jsonargparse turns into the command's options and
``--help``; the function checks its arguments, builds what it needs and calls the library (``cli.COMMANDS``
maps the command names to them). Heavy imports stay inside the functions, so that ``--help`` is quick.
"""
