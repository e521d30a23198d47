"""Deprecated alias: this module is now simvodis_data.core.durable; the old path goes in the next release."""
import warnings

from ..core.durable import *  # noqa: F401,F403

warnings.warn("simvodis_data.pipeline.durable is now simvodis_data.core.durable", DeprecationWarning, stacklevel=2)
