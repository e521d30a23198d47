"""Deprecated alias: this module is now simvodis_data.core.errors; the old path goes in the next release."""
import warnings

from ..core.errors import ExistingOutput, InputError, MissingExtra, MissingInput, UnknownName, UsageError  # noqa: F401

warnings.warn("simvodis_data.pipeline.errors is now simvodis_data.core.errors", DeprecationWarning, stacklevel=2)
