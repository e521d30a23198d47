"""Infer: a video or image folder -> trajectory, depth, boxes, classes and masks (docs/INFER.md).

plan.py     every usage error before torch loads: the source, the output, the options
source.py   the frames to run on: a video, a folder or a stored sequence, normalized as ingest would
run.py      `infer`: one pass of the trained network, written whole or not at all
outputs.py  the files it writes (PNGs, trajectory, COCO JSON, the recording)
"""
from .. import lazy

# `from simvodis_data.pipeline.infer import InferOptions, infer` keeps working, loaded on first use.
_WHERE = {"infer": "run", "InferOptions": "plan", "plan": "plan"}
__all__ = sorted(_WHERE)

__getattr__ = lazy.names_from(__name__, _WHERE)
