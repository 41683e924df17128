"""The commands of ``gpa-adapt``, one module each: ``HELP``, ``ARGUMENTS`` (data) and ``run(args)``.

:mod:`gpa_adapt.cli` builds the parser from them; each ``run`` is one library call. Shared pieces
(argument definitions, the recipe and model named on the command line) are in :mod:`.common`.
"""
