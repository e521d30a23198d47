"""Mix: ingested DATA/<dataset>/ stores -> one shuffled, sharded training set MIX/ (docs/FORMAT.md, "Mix folder").

The modules, in the order a mix runs through them:
- sources.py: what a mix reads of each DATA/<dataset>/ folder (splits, scene facts, sequence metadata);
- guard.py: the leakage guard, which refuses any mix that would hold a frame of a test scene;
- order.py: the seeded order, a pure function of the seed and each triplet's identity;
- plan.py: selecting, checking, weighting and ordering the triplets (a Dask dataframe job);
- frames.py: reading a shard's source frames; shard.py: the task that builds one output shard;
- materialize.py: the output folder, one task per output shard, then mix.json;
- recipes.py: the shipped variants and recipe files, with their weights.
The mix folder's names and mix.json are storage's (pipeline/storage/mix_folder.py), shared with the stream.

Paths may be fsspec URLs (s3://...), opened with `storage_options`.
"""
from .. import lazy

# Loaded on first use: importing one module needs none of planning's pandas and Dask.
_WHERE = {"FORMAT_VERSION": ".storage.mix_folder", "MANIFEST_COLUMNS": ".storage.mix_folder",
          "read_mix_json": ".storage.mix_folder",
          "LeakageError": "guard", "MixShardTask": "shard", "mix": "materialize", "MIX_SPLITS": "plan",
          "MixPlan": "plan", "plan_mix": "plan", "SourceArray": "sources", "SourceInfo": "sources",
          "read_source_info": "sources"}
__all__ = sorted(_WHERE)

__getattr__ = lazy.names_from(__name__, _WHERE)
