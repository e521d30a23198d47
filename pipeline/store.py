"""Deprecated alias: this module is now simvodis_data.pipeline.storage.store; the old path goes in the next release."""
import warnings

from .storage.store import *  # noqa: F401,F403
from .storage.store import open_store  # noqa: F401 (the documented name)

warnings.warn("simvodis_data.pipeline.store is now simvodis_data.pipeline.storage.store", DeprecationWarning, stacklevel=2)
