"""Deprecated alias: this module is now simvodis_data.core.pictures; the old path goes in the next release."""
import warnings

from ..core.pictures import *  # noqa: F401,F403

warnings.warn("simvodis_data.pipeline.pictures is now simvodis_data.core.pictures", DeprecationWarning, stacklevel=2)
