"""The ``mhch`` command line: one module per command group, assembled in ``main``."""
