"""The ``dwmp`` command line: parsing, wiring and printing only."""
