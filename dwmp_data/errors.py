"""The project's one family of user errors.

A :class:`DwmpError` is a failure the user can fix (an unknown name, a bad option value, a missing
or damaged file, a checkpoint that does not fit): the CLI prints its message as one line and exits
with status 2. Anything else is a bug and keeps its traceback. The subclasses also derive from the
builtin a caller would naturally catch (``ValueError``, ``FileNotFoundError``, ...), so library
users can keep catching those.
"""

from __future__ import annotations


class DwmpError(Exception):
    """Base of every error whose message alone tells the user what to do."""


class UsageError(DwmpError, ValueError):
    """An option or argument value that cannot be used (unknown name, out of range, inconsistent)."""


class MissingError(DwmpError, FileNotFoundError):
    """A file or directory the command needs does not exist."""


class ExistsError(DwmpError, FileExistsError):
    """An output already exists and would be overwritten."""


class DatasetError(DwmpError, ValueError):
    """A dataset is missing, of another schema, or damaged; the message says which and how."""


class SceneError(UsageError):
    """An obstacle family, split or scene parameter that does not exist."""


class AssetError(DwmpError, RuntimeError):
    """The G1 model or walking policies are missing, damaged or could not be fetched."""
