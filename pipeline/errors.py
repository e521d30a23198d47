"""The product's errors live in simvodis_data.core.errors; this is their documented path for Python callers (README,
Layout), naming the same classes."""
from ..core.errors import ExistingOutput, InputError, MissingExtra, MissingInput, UnknownName, UsageError  # noqa: F401
