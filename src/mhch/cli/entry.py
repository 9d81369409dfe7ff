"""The ``mhch`` script. Ctrl-C while the command line starts up (importing numpy, pydantic and
the command modules, before a command's own handler is in place) exits with status 130 and one
line, as a command interrupted later does, instead of a traceback from deep inside an import."""

from __future__ import annotations

import sys

INTERRUPTED = 130  # mhch.cli.output.EXIT_INTERRUPTED, not imported: this module must stay bare


def main() -> None:
    try:
        from mhch.cli.main import app

        app()
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        sys.exit(INTERRUPTED)


if __name__ == "__main__":  # python -m mhch.cli.entry
    main()
