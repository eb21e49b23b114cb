"""Errors shared across tokenbench."""


class UsageError(Exception):
    """Bad user input (arguments, files): the CLI prints it and exits with code 2, touching nothing."""
