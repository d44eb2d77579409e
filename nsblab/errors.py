"""Errors that come from what the user gave us; the command line turns them into exit code 2."""


class UserError(Exception):
    """Bad input (a config, an argument, a port): the message names what is wrong and where."""
