"""Deprecated alias: this module is now simvodis_data.pipeline.storage.verify; the old path goes in the next release."""
import warnings

from .storage.verify import *  # noqa: F401,F403
from .storage.verify import verify  # noqa: F401 (the documented name)

warnings.warn("simvodis_data.pipeline.verify is now simvodis_data.pipeline.storage.verify", DeprecationWarning, stacklevel=2)
