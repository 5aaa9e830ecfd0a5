"""The one exception type that sightlink raises for input a user can correct."""


class SightlinkError(ValueError):
    """Bad input: a broken map, a point outside free space, a non-finite number, ...

    The message is one line a user can act on; CLIs print it and exit with status 2.
    """
