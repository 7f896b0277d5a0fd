"""The ``scps record``, ``scps train`` and ``scps verify`` subcommands."""
