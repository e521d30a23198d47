"""Run the CLI and SIGKILL the process in the middle of its N-th write of one kind of file (the tests' kill -9
harness).

    python tests/kill_at.py N ingest tum RAW --out DATA ...          # the N-th shard file
    python tests/kill_at.py KIND:N ingest tum RAW --out DATA ...     # the N-th file of KIND (see KINDS)

Every file a step may take for complete goes through pipeline/location.write_whole. On the N-th call for a file of
the kind, the process first leaves half the bytes in a temp file named as a real writer names it locally (what a
kill during the write leaves behind), then kills itself: nothing of Python's shutdown runs, as with kill -9.
"""
from __future__ import annotations

import os
import signal
import sys

from pipeline import durable, location

KINDS = {
    "shard": lambda path: "/c/" in path,  # a shard file of a store or a mix
    "mark": lambda path: ".shards/" in path,  # an ingest shard's done marker
    "partial": lambda path: "/partial/" in path and path.endswith((".parquet", ".report.json")),  # a sequence's
    "manifest": lambda path: path.endswith(("/frames.parquet", "/triplets.parquet")) and "/partial/" not in path,
    "ingest.json": lambda path: path.endswith("/ingest.json"),
}


def install(kill_at: int | str) -> None:
    """Make this process die in the middle of its `kill_at`-th write of a file of one kind ("KIND:N", or N for
    shard files)."""
    kind, _, n = str(kill_at).rpartition(":")
    wanted, kill_at = KINDS[kind or "shard"], int(n)
    real = location.write_whole
    count = [0]

    def dying(fs, path, data, **kw):
        if wanted(path):
            count[0] += 1
            if count[0] == kill_at:
                if location.is_local(fs):
                    os.makedirs(os.path.dirname(path), exist_ok=True)
                    whole = data if isinstance(data, bytes) else b"".join(data)
                    with open(durable.temp_name(path), "wb") as f:
                        f.write(whole[:len(whole) // 2])
                os.kill(os.getpid(), signal.SIGKILL)
        return real(fs, path, data, **kw)

    location.write_whole = dying


def main() -> None:
    install(sys.argv[1])
    from pipeline.cli import app

    app(sys.argv[2:], prog_name="simvodis-data")


if __name__ == "__main__":
    main()
