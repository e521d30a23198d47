"""Stream: a MIX/ folder -> triplets for a PyTorch trainer, each exactly once per epoch (docs/STREAM.md).

loader.py   TripletStream: the epoch's order, ranks and workers, resume, the checked shard reads
augment.py  the seeded augmentation (colour, flip with K)
workers.py  DataLoader workers that live across epochs: the (epoch, start) handshake
pool.py     batches in shared buffers the workers fill and the trainer hands back
"""
from .. import lazy

# `from simvodis_data.pipeline.stream import TripletStream` (README, docs/STREAM.md), loaded on first use:
# the QA page imports augment.py without torch's loader machinery.
_WHERE = {"TripletStream": "loader", "ShardError": "loader", "epoch_order": "loader", "rank_count": "loader"}
__all__ = sorted(_WHERE)

__getattr__ = lazy.names_from(__name__, _WHERE)
