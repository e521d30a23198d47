"""Storage, which every stage imports: where files live and how their bytes are written and read back.

location.py   local paths and fsspec URLs, one interface (`Folder`)
shards.py     Zarr v3 shard files written and read directly, each chunk's CRC32C checked
checked.py    checked reads of a stored array: never fill values, damage named by file and shard
store.py      a DATA/<dataset>/ store: opening it, its arrays, ingest.json
mix_folder.py a MIX/ folder: its names and mix.json
contents.py   the files a store or mix consists of and their recorded checksums
verify.py     `verify`: every byte of a store or mix against that record
lock.py       the one-writer lock beside an output folder
"""
