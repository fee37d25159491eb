"""One module per ``hil`` command, imported only when that command runs (:mod:`hil.tools.cli`).

Each has ``DESCRIPTION`` (the text of ``hil CMD --help``, or None), ``add_arguments(parser)``
and ``run(args) -> int`` (the exit code). What they share is in :mod:`.common`. The commands
print (their output, their readiness lines); the library modules they call log.
"""
