"""The product's errors live in simvodis_data.core.errors; this path is the documented one and stays (the stream
stage imports it still), naming the same classes."""
from ..core.errors import *  # noqa: F401,F403
from ..core.errors import ExistingOutput, InputError, MissingExtra, MissingInput, UnknownName, UsageError  # noqa: F401
