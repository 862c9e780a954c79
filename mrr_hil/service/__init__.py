"""The service: the system (bus, loop, robot), tasks and their records, settings, the CLI."""
