"""Ingest from archives against the same sequence unpacked, and the ways to read a .tgz's members.

    python benchmarks/archives.py [--frames 120] [--repeat 2] [--no-strategies]

Each way runs in its own process (peak RSS is that process's) with TMPDIR pointing at an empty folder whose
size is reported after the run (temporary disk). Ways: the unpacked folder; the .zip; the .tgz (indexed_gzip,
what ingest uses); the .zip from a moto S3 server; the .zip over HTTP range requests on loopback. Then the
ways to read every frame of a .tgz in ingest's order (rgb i, depth i, rgb i+1, …): Python's tarfile over
plain gzip (a backward seek inflates again from the start), tarfile over indexed_gzip read through its
buffered file (each read after a seek inflates the whole 4 MiB buffer) and through the unbuffered reader
beneath it (what ingest does), and one sequential pass over all members (tarfile's stream mode: the floor,
but only in the archive's own order). `--no-strategies` leaves those out (plain gzip is quadratic: minutes
at 60 frames).

CPU time is the child's own (the S3 and HTTP servers run in the parent): the figure to compare on a loaded
machine, where wall-clock rates follow the load.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _ingest_once(way: str, path: str, out: str) -> dict:
    from simvodis_data.adapters import archives
    from simvodis_data.pipeline.ingest.run import IngestOptions, ingest

    t0, cpu0 = time.perf_counter(), time.process_time()
    parts = archives.split(archives.mount(path))
    if parts:  # opened once per process: what ingest would pay on first use (the index, a remote client)
        archives.archive(parts[0])
    cpu_open = time.process_time() - cpu0
    summary = ingest("tum", [path], out, IngestOptions(scheduler="threads", workers=1), progress=False)
    seconds = time.perf_counter() - t0
    return {"way": way, "frames": summary["counts"]["frames"], "seconds": seconds,
            "cpu": time.process_time() - cpu0, "cpu_open": cpu_open, "rss_mb": _peak_rss_mb()}


def _peak_rss_mb() -> float:
    """This process's peak RSS (VmHWM: unlike ru_maxrss, not inherited across the exec from the parent)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _tgz_reads(way: str, path: str) -> dict:
    """Every rgb and depth member read in ingest's order, the way named."""
    import gzip
    import tarfile

    t0, cpu0 = time.perf_counter(), time.process_time()
    total = 0
    if way == "tar-stream":
        with tarfile.open(path, "r|gz") as tar:
            for info in tar:
                if info.isfile():
                    total += len(tar.extractfile(info).read())
    else:
        raw = open(path, "rb")
        if way == "tar-gzip":
            stream = gzip.GzipFile(fileobj=raw)
        else:
            import indexed_gzip
            stream = indexed_gzip.IndexedGzipFile(fileobj=raw, spacing=1 << 20)
        reader = stream.raw if way == "tar-indexed-gzip-raw" else stream
        with tarfile.open(fileobj=stream, mode="r:") as tar:
            members = {m.name: m for m in tar.getmembers() if m.isfile()}
            rgb = sorted(n for n in members if "/rgb/" in n)
            depth = sorted(n for n in members if "/depth/" in n)
            for a, b in zip(rgb, depth):
                for name in (a, b):
                    reader.seek(members[name].offset_data)
                    total += len(reader.read(members[name].size))
    return {"way": way, "seconds": time.perf_counter() - t0, "cpu": time.process_time() - cpu0, "bytes": total,
            "rss_mb": _peak_rss_mb()}


def _child(args: list[str], env: dict | None = None) -> dict:
    tmp = tempfile.mkdtemp(prefix="bench-tmp-")
    out = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, check=True,
                         env={**os.environ, **(env or {}), "TMPDIR": tmp})
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["tmp_bytes"] = sum(f.stat().st_size for f in Path(tmp).rglob("*") if f.is_file())
    return result


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--no-strategies", action="store_true", help="leave out the .tgz read strategies")
    parser.add_argument("--child", nargs="*")
    args = parser.parse_args()
    if args.child:
        kind, *rest = args.child
        print(json.dumps(_ingest_once(*rest) if kind == "ingest" else _tgz_reads(*rest)))
        return

    from simvodis_data.pipeline.fixtures.archives import pack
    from simvodis_data.pipeline.fixtures.http import serve
    from simvodis_data.pipeline.fixtures.tum import write_tum

    print(f"load average {os.getloadavg()[0]:.1f} at the start")
    work = Path(tempfile.mkdtemp(prefix="bench-archives-"))
    seq = write_tum(work / "raw", frames=args.frames, freiburg=1, name="bench")
    zpath = pack(work / f"{seq.name}.zip", seq.parent, [seq], "zip")
    tpath = pack(work / f"{seq.name}.tgz", seq.parent, [seq], "tgz")
    print(f"{args.frames} frames of 640x480: folder {sum(f.stat().st_size for f in seq.rglob('*') if f.is_file()) / 1e6:.1f} MB, "
          f"zip {zpath.stat().st_size / 1e6:.1f} MB, tgz {tpath.stat().st_size / 1e6:.1f} MB")

    from moto.server import ThreadedMotoServer
    import s3fs
    import socket
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    moto = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    import logging
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    moto.start()
    options = {"key": "testing", "secret": "testing",
               "client_kwargs": {"endpoint_url": f"http://127.0.0.1:{port}", "region_name": "us-east-1"}}
    fs = s3fs.S3FileSystem(**options)
    fs.call_s3("create_bucket", Bucket="raw")
    fs.put(str(zpath), f"raw/{zpath.name}")
    s3_env = {"FSSPEC_S3": json.dumps(options)}  # input archives take fsspec's configuration

    rows: dict[str, list[dict]] = {}
    with serve(work) as base:
        ways = [("folder", str(seq), {}), ("zip", str(zpath), {}), ("tgz", str(tpath), {}),
                ("zip on S3 (moto)", f"s3://raw/{zpath.name}", s3_env), ("zip over HTTP", f"{base}/{zpath.name}", {})]
        for r in range(args.repeat):
            for way, path, env in ways:
                rows.setdefault(way, []).append(_child(["--child", "ingest", way, path, str(work / f"out{r}-{len(rows)}")], env))
    moto.stop()
    print(f"load average {os.getloadavg()[0]:.1f} after the ingests")
    best = {way: min(runs, key=lambda x: x["seconds"]) for way, runs in rows.items()}
    floor = best["folder"]["frames"] / best["folder"]["seconds"]
    cpu_floor = best["folder"]["cpu"] / best["folder"]["frames"]
    # CPU time per frame is the figure to compare on a loaded machine (wall-clock rates follow the load)
    # opening an archive (its index; for S3 and HTTP the client's imports and set-up) is paid once per archive
    # and process; the rest is what each frame costs
    print("\nway                  frames/s  vs folder  CPU ms/frame  vs folder  open CPU s  after open ms/frame  "
          "vs folder  peak RSS MB  temp disk B")
    for way, row in best.items():
        rate, cpu = row["frames"] / row["seconds"], row["cpu"] / row["frames"]
        after = (row["cpu"] - row["cpu_open"]) / row["frames"]
        print(f"{way:<20} {rate:8.1f}  {rate / floor:9.2f}  {cpu * 1e3:12.0f}  {cpu_floor / cpu:9.2f}  "
              f"{row['cpu_open']:10.2f}  {after * 1e3:19.0f}  {cpu_floor / after:9.2f}  {row['rss_mb']:11.0f}  "
              f"{row['tmp_bytes']:11d}")

    if args.no_strategies:
        return
    print("\n.tgz member reads in ingest's order (rgb i, depth i, …)")
    for way in ("tar-stream", "tar-gzip", "tar-indexed-gzip", "tar-indexed-gzip-raw"):
        row = min((_child(["--child", "tgz", way, str(tpath)]) for _ in range(args.repeat)), key=lambda x: x["seconds"])
        print(f"{way:<20} {row['seconds']:7.2f} s  CPU {row['cpu']:6.2f} s  {row['bytes'] / row['cpu'] / 1e6:7.1f} MB per CPU s  "
              f"peak RSS {row['rss_mb']:.0f} MB  temp disk {row['tmp_bytes']} B")


if __name__ == "__main__":
    main()
