"""Errors raised by the dataset reader and writer."""

from __future__ import annotations


class DatasetError(ValueError):
    """A dataset on disk (or an episode handed to the writer) is not what schema v1 expects.

    The message is always one line that starts with the offending file or field and
    says what was expected vs found, so it can be grepped out of training logs.
    """

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).splitlines()))
