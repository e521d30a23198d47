"""Mix: ingested DATA/<dataset>/ stores -> one shuffled, sharded training set MIX/ (docs/FORMAT.md, "Mix folder").

The rooms, in the order a mix runs through them:
- sources.py: what a mix reads of each DATA/<dataset>/ folder (splits, scene facts, sequence metadata);
- guard.py: the leakage guard, which refuses any mix that would hold a frame of a test scene;
- order.py: the seeded order, a pure function of the seed and each triplet's identity;
- plan.py: selecting, checking, weighting and ordering the triplets (a Dask dataframe job);
- frames.py: reading a shard's source frames; shard.py: the task that builds one output shard;
- materialize.py: the output folder, one task per output shard, then mix.json;
- folder.py: the mix folder's names and its mix.json, shared with the stream and `inspect`.

Paths may be fsspec URLs (s3://...), opened with `storage_options`.
"""
import importlib

# Loaded on first use: the stream reads mix.json through folder.py and needs none of planning's pandas and Dask.
_WHERE = {"FORMAT_VERSION": "folder", "MANIFEST_COLUMNS": "folder", "read_mix_json": "folder",
          "LeakageError": "guard", "ShardTask": "shard", "mix": "materialize", "SPLITS": "plan",
          "MixPlan": "plan", "plan_mix": "plan", "SourceArray": "sources", "SourceInfo": "sources",
          "open_source": "sources"}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
