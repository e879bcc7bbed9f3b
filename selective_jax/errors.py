"""The project's one base class for errors a user can fix.

Every command catches :class:`UserError`, prints its message as one ``error: ...`` line
and exits with status 2; anything else is a bug and keeps its traceback. Each layer
has its own subclass, so library callers can tell them apart.
"""


class UserError(ValueError):
    """Input the project cannot work with; the message is one line naming the file,
    flag or option and saying what to do."""


class ConfigError(UserError):
    """An architecture or recipe option that a model cannot be built or trained with."""


class CheckpointError(UserError):
    """A checkpoint that cannot be read, or does not fit the model it is loaded into."""


class DatasetError(UserError):
    """A dataset folder, file or argument that cannot be read as asked."""
