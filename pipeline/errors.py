"""Errors that reach the user as one clear line (the CLI prints them without a traceback)."""


class FlightfuseError(Exception):
    """A problem with the user's input or environment, worded for the user."""


class LogFormatError(FlightfuseError):
    """The file is not a log we can read, or it is damaged beyond recovery."""


class ConfigError(FlightfuseError):
    """A parameter, preset or override is invalid."""
