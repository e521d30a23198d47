"""What limits the stream's decode: the mix's codec against LZ4 and plain zstd, and a plain copy, on real frames.

    python benchmarks/codecs.py [--work DIR] [--repeats 30]

One 640x192 frame at a time (a codec that sees a whole triplet could match a frame against the previous one,
which real consecutive frames do not offer): the real TUM and NYU sample frames (tests/data/real, centre-cropped
and resized as ingest's --fit crop: benchmarks/peers.py's real_frames) and, with --work, the three rendered frames
of the first triplet of benchmarks/peers.py's mix there. For each codec: bytes, ratio to the raw 368,640, and the
best of --repeats single-threaded decodes into a buffer (perf_counter), as the stream decodes:
  mix      Blosc zstd level 1, bitshuffle (the mix's codec, docs/FORMAT.md; numcodecs, as shards.py decodes)
  store    Blosc LZ4 level 5, bitshuffle (the ingested store's codec)
  blosc-lz4-noshuffle, blosc-zstd1-noshuffle   the same without the bit transposition
  zstd-1, lz4  plain zstandard level 1 and the LZ4 frame format (python-zstandard, python-lz4)
  crc32c   the checksum every chunk carries (google_crc32c over the stored bytes of the mix codec)
  memcpy   numpy copy of the raw frame into the buffer: the floor of any decode
Nothing is written: the store format (docs/FORMAT.md) is a public contract and is not changed here.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def best_ms(fn, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best * 1e3


def codecs() -> dict:
    """name -> (encode bytes -> bytes, decode (bytes, out) -> None)."""
    import lz4.frame
    import numcodecs
    import zstandard

    numcodecs.blosc.use_threads = False  # one thread, as a stream worker decodes
    blosc = {"mix": numcodecs.Blosc("zstd", 1, numcodecs.Blosc.BITSHUFFLE),
             "store": numcodecs.Blosc("lz4", 5, numcodecs.Blosc.BITSHUFFLE),
             "blosc-lz4-noshuffle": numcodecs.Blosc("lz4", 5, numcodecs.Blosc.NOSHUFFLE),
             "blosc-zstd1-noshuffle": numcodecs.Blosc("zstd", 1, numcodecs.Blosc.NOSHUFFLE)}
    out = {k: (c.encode, lambda b, o, c=c: c.decode(b, out=o)) for k, c in blosc.items()}
    zc, zd = zstandard.ZstdCompressor(level=1), zstandard.ZstdDecompressor()
    out["zstd-1"] = (zc.compress, lambda b, o: o.reshape(-1).__setitem__(slice(None), np.frombuffer(zd.decompress(b), np.uint8)))
    out["lz4"] = (lz4.frame.compress, lambda b, o: o.reshape(-1).__setitem__(slice(None), np.frombuffer(lz4.frame.decompress(b), np.uint8)))
    return out


def figures(frames: dict[str, np.ndarray], repeats: int) -> list[dict]:
    import google_crc32c

    rows = []
    for name, f in frames.items():
        f = np.ascontiguousarray(f)
        raw, buf = f.tobytes(), np.empty_like(f)
        for codec, (enc, dec) in codecs().items():
            blob = enc(raw)
            dec(blob, buf)
            assert np.array_equal(buf, f), (name, codec)
            rows.append({"frame": name, "codec": codec, "bytes": len(blob), "ratio": len(raw) / len(blob),
                         "ms": best_ms(lambda: dec(blob, buf), repeats)})
        mix_blob = codecs()["mix"][0](raw)
        rows.append({"frame": name, "codec": "crc32c", "bytes": len(mix_blob), "ratio": None,
                     "ms": best_ms(lambda: google_crc32c.value(mix_blob), repeats)})
        src = np.frombuffer(raw, np.uint8)
        rows.append({"frame": name, "codec": "memcpy", "bytes": len(raw), "ratio": 1.0,
                     "ms": best_ms(lambda: np.copyto(buf.reshape(-1), src), repeats)})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", default=None, help="benchmarks/peers.py's --work (its mix's rendered frames)")
    p.add_argument("--repeats", type=int, default=30)
    args = p.parse_args(argv)
    from benchmarks.peers import real_frames

    frames = real_frames((640, 192))
    if args.work:
        from simvodis_data.pipeline.stream.loader import TripletStream

        s = next(iter(TripletStream(Path(args.work) / "mix", shuffle=False)))
        for i, which in enumerate(("prev", "center", "next")):
            frames[f"rendered {which}"] = s["frames"][i].permute(1, 2, 0).numpy()
    load = loadavg()
    rows = figures(frames, args.repeats)
    print(f"640x192 frames, best of {args.repeats} single-threaded decodes; load {load} -> {loadavg()}\n")
    print("| frame | codec | bytes | ratio | decode ms | MB/s out |\n| --- | --- | ---: | ---: | ---: | ---: |")
    for r in rows:
        ratio = "" if r["ratio"] is None else f"{r['ratio']:.2f}"
        print(f"| {r['frame']} | {r['codec']} | {r['bytes']:,} | {ratio} | {r['ms']:.3f} | {368640 / r['ms'] / 1e3:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
