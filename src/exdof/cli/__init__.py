"""The ``exdof`` command line: thin argument parsing over the library; no logic lives here."""
