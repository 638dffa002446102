"""Exceptions that carry a message meant for the user: what went wrong, with which
input, and what to do about it."""


class YoNoSplatError(Exception):
    """Base class of the project's own errors."""


class InputError(YoNoSplatError, ValueError):
    """Unusable input: unreadable images, unknown formats, impossible camera data."""


class CheckpointError(YoNoSplatError):
    """A checkpoint that is missing, corrupt, unsafe to load or of another architecture."""


class Cancelled(YoNoSplatError):
    """The caller asked to stop (cancel event set); nothing was written."""
