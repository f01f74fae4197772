"""Exceptions raised for bad input.

Every check of user data raises :class:`InputError` (a ``ValueError``) with a
message that names the file, array or field and the first offending index, so
that no numba traceback ever reaches a user.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input data: the message names the array/field and the first bad index."""
