"""Run the CLI and SIGKILL the process in the middle of its N-th write of a chosen file (the tests' kill -9 harness).

    python tests/kill_at.py N ingest tum RAW --out DATA ...            # the N-th shard-file write
    python tests/kill_at.py KIND:N ingest tum RAW --out DATA ...       # the N-th file of KIND (see KINDS)
    python tests/kill_at.py chunk:2 mix ...                            # the second chunk of a mix's K
    python tests/kill_at.py mix.json:1 mix ...                         # the first write of a name ending so
    python tests/kill_at.py pause:/c/:2:FLAG mix ...                   # no kill: wait at the 2nd shard write

Every file a step may take for complete goes through pipeline/location.write_whole. On the N-th call for a
matching path the process first leaves half the bytes in a temp file named as a real writer names it locally
(what a kill during the write leaves behind), then kills itself: nothing of Python's shutdown runs, as with
kill -9. `pause:MATCH:N:FLAG` instead creates FLAG there and waits until FLAG is removed, then writes on: a run
held open in the middle (lock tests).
"""
from __future__ import annotations

import os
import signal
import sys
import time

from simvodis_data.core import durable
from simvodis_data.pipeline.storage import location

KINDS = {
    "shard": lambda path: "/c/" in path and "/K/c/" not in path,  # a shard file of a store or a mix
    "chunk": lambda path: "/K/c/" in path,  # a chunk of a mix's K (one a shard)
    "mark": lambda path: ".shards/" in path,  # an ingest shard's done marker
    "partial": lambda path: "/partial/" in path and path.endswith((".parquet", ".report.json")),  # a sequence's
    "manifest": lambda path: path.endswith(("/frames.parquet", "/triplets.parquet")) and "/partial/" not in path,
    "ingest.json": lambda path: path.endswith("/ingest.json"),
}


def _matcher(match: str):
    """A KINDS name, `/c/` (a shard), or any other text: paths ending with it."""
    if match in KINDS:
        return KINDS[match]
    return KINDS["shard"] if match == "/c/" else (lambda path: path.endswith(match))


def install(kill_at: int, match: str = "shard", pause: str | None = None) -> None:
    """Make this process die in the middle of its `kill_at`-th write of a path `match` names (or, with `pause`,
    create that file and wait there until it is removed)."""
    wanted = _matcher(match)
    real = location.write_whole
    count = [0]

    def dying(fs, path, data, **kw):
        if wanted(path):
            count[0] += 1
            if count[0] == kill_at and pause:
                open(pause, "w").close()
                while os.path.exists(pause):
                    time.sleep(0.05)
            elif count[0] == kill_at:
                if location.is_local(fs):
                    os.makedirs(os.path.dirname(path), exist_ok=True)
                    whole = data if isinstance(data, bytes) else b"".join(data)
                    with open(durable.temp_name(path), "wb") as f:
                        f.write(whole[:len(whole) // 2])
                os.kill(os.getpid(), signal.SIGKILL)
        return real(fs, path, data, **kw)

    location.write_whole = dying


def parse(spec: str) -> tuple[int, str, str | None]:
    """(N, match, pause flag) of `N`, `KIND:N`, `SUFFIX:N` or `pause:MATCH:N:FLAG`."""
    if spec.startswith("pause:"):
        _, match, n, flag = spec.split(":", 3)
        return int(n), match, flag
    if ":" in spec:
        match, n = spec.rsplit(":", 1)
        return int(n), match, None
    return int(spec), "shard", None


def main() -> None:
    install(*parse(sys.argv[1]))
    from simvodis_data.pipeline.cli.main import app

    app(sys.argv[2:], prog_name="simvodis-data")


if __name__ == "__main__":
    main()
