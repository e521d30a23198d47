"""Run the CLI and SIGKILL the process in the middle of its N-th shard-file write (the tests' kill -9 harness).

    python tests/kill_at.py N ingest tum RAW --out DATA ...

Every shard file goes through pipeline/location.write_whole. On the N-th call for a shard (a path with a
`/c/` key) the process first leaves half the bytes in a temp file named as a real writer names it locally (what
a kill during the write leaves behind), then kills itself: nothing of Python's shutdown runs, as with kill -9.
"""
from __future__ import annotations

import os
import signal
import sys

from pipeline import durable, location


def install(kill_at: int) -> None:
    """Make this process die in the middle of its `kill_at`-th shard-file write."""
    real = location.write_whole
    count = [0]

    def dying(fs, path, data, **kw):
        if "/c/" in path:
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
    install(int(sys.argv[1]))
    from pipeline.cli import app

    app(sys.argv[2:], prog_name="simvodis-data")


if __name__ == "__main__":
    main()
