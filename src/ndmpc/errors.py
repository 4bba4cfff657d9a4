"""The errors a user can cause, and mend.

Anything raised as :class:`UserError` (a config that cannot be flown, a vehicle id that is not
in it, a router that does not answer, a missing optional package) ends a command with its
message and exit code 2, never a traceback: the message names the cause and the fix.
"""

from __future__ import annotations


class UserError(Exception):
    """A problem with what the user asked for; the message says what and how to mend it."""
