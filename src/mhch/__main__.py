"""``python -m mhch``: the ``mhch`` command line, for an environment without its script on PATH."""

from mhch.cli.entry import main

main()
