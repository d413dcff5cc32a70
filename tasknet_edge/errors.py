"""The one exception type that means "the user's input is wrong".

The CLI turns it into a single line on stderr and exit code 2, never a traceback.
"""


class UserError(Exception):
    """Bad input from the user: unknown names, wrong shapes, corrupt or missing files, values out of range."""


def choices(name: str, value: object, valid: list[str] | tuple[str, ...]) -> UserError:
    """An error for an unknown name that lists what is valid."""
    return UserError(f"unknown {name} {value!r}; valid: {', '.join(sorted(map(str, valid)))}")
