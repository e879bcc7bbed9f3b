"""The data layer's one exception type."""


class DatasetError(ValueError):
    """A dataset folder, file or argument that cannot be read as asked.

    The message is one line naming the path (or argument) and what to do.
    """
