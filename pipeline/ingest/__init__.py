"""Ingest: raw dataset files (through an adapter) -> a DATA/<dataset>/ store (docs/FORMAT.md).

options.py    IngestOptions and their checks, shared with infer
run.py        `ingest`: the target, the adapter's sequences, the tables, ingest.json last
write.py      one task per sequence: frames normalized and written a shard at a time, resumable
target.py     the output folder: resume, --overwrite, the files an interrupted run left
normalize.py  intrinsics, resolution and crop made uniform (K transformed exactly)
motion.py     the camera's motion between frames, for the motion filter and thumbnails
triplets.py   triplets (t-k, t, t+k) chosen by time
"""
from .. import lazy

# `from simvodis_data.pipeline.ingest import ingest` (README) keeps working; loaded on first use so that
# importing one of the rooms above does not import the whole stage.
_WHERE = {"ingest": "run", "dataset_dir": "run", "IngestOptions": "options", "check_ingest_options": "options"}
__all__ = sorted(_WHERE)

__getattr__ = lazy.names_from(__name__, _WHERE)
