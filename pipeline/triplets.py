"""Deprecated alias: this module is now simvodis_data.pipeline.ingest.triplets; the old path goes in the next release."""
import warnings

from .ingest.triplets import *  # noqa: F401,F403
from .ingest.triplets import sample_frames  # noqa: F401 (the documented name)

warnings.warn("simvodis_data.pipeline.triplets is now simvodis_data.pipeline.ingest.triplets", DeprecationWarning, stacklevel=2)
