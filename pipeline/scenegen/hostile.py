"""Small files whose headers ask for huge allocations, for the tests and benchmarks/reliability.py.

Each is a well-formed file of its format (a decoder that trusted the header would go on to allocate and fill
what it claims), built in well under a second: a zlib stream of n zeros is one 16 MiB block compressed once,
after a full flush, and repeated (a full flush resets the compressor, so every further block's bytes are the
same), closed with the Adler-32 of the whole.
"""
from __future__ import annotations

import os
import resource
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import h5py
import numpy as np

from simvodis_data.pipeline.scenegen.scannet import COLOR_SIZE, DEPTH_SIZE, K_COLOR, K_DEPTH, sens_frame, sens_header

BLOCK = 1 << 24
ADLER_MOD = 65521


def zlib_zeros(prefix: bytes, zeros: int) -> Iterator[bytes]:
    """A zlib stream of `prefix` followed by `zeros` zero bytes, in pieces."""
    comp = zlib.compressobj(9)
    yield comp.compress(prefix) + comp.flush(zlib.Z_FULL_FLUSH)
    full, rest = divmod(zeros, BLOCK)
    if full:
        block = comp.compress(bytes(BLOCK)) + comp.flush(zlib.Z_FULL_FLUSH)
        for _ in range(full):
            yield block
    if rest:
        yield comp.compress(bytes(rest)) + comp.flush(zlib.Z_FULL_FLUSH)
    adler = zlib.adler32(prefix)
    a, b = adler & 0xFFFF, adler >> 16
    b = (b + a * zeros) % ADLER_MOD  # each zero byte adds the unchanged sum `a` to `b`
    yield comp.flush(zlib.Z_FINISH)[:-4] + struct.pack(">I", (b << 16) | a)


def _png_chunk(kind: bytes, pieces: list[bytes]) -> bytes:
    crc = zlib.crc32(kind)
    for p in pieces:
        crc = zlib.crc32(p, crc)
    return struct.pack(">I", sum(map(len, pieces))) + kind + b"".join(pieces) + struct.pack(">I", crc)


def write_png_bomb(path: str | Path, size: tuple[int, int], bit_depth: int = 8, channels: int = 1) -> Path:
    """A valid all-black PNG of `size` (W, H): 32768x32768 16-bit RGBA is 8 GiB of pixels in 8.3 MB."""
    W, H = size
    colour_type = {1: 0, 2: 4, 3: 2, 4: 6}[channels]
    row = 1 + W * channels * bit_depth // 8  # each row: a filter byte, then the samples
    ihdr = struct.pack(">IIBBBBB", W, H, bit_depth, colour_type, 0, 0, 0)
    data = b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", [ihdr]) + _png_chunk(b"IDAT", list(zlib_zeros(b"", row * H)))
    path = Path(path)
    path.write_bytes(data + _png_chunk(b"IEND", []))
    return path


def jpeg_claiming(jpeg: bytes, size: tuple[int, int]) -> bytes:
    """A JPEG's bytes with its frame header (SOF0/1/2) rewritten to claim `size` (W, H)."""
    pos = 2
    while pos + 4 <= len(jpeg):
        marker, length = jpeg[pos + 1], struct.unpack(">H", jpeg[pos + 2:pos + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2):
            return jpeg[:pos + 5] + struct.pack(">HH", size[1], size[0]) + jpeg[pos + 9:]
        pos += 2 + length
    raise ValueError("no SOF0/1/2 marker in the JPEG")


def write_mat5_bomb(path: str | Path, dims: tuple[int, int, int] = (1024, 1024, 511)) -> Path:
    """A MATLAB v5 .mat with one compressed double array `Position3DGrid` of `dims`, all zeros: the default is
    4.3 GB of doubles in a 4 MB file."""
    nbytes = int(np.prod(dims)) * 8
    name = b"Position3DGrid"
    sub = lambda kind, body: struct.pack("<II", kind, len(body)) + body + bytes(-len(body) % 8)
    flags = sub(6, struct.pack("<II", 6, 0))  # miUINT32: class double
    header = flags + sub(5, struct.pack("<3i", *dims)) + sub(1, name) + struct.pack("<II", 9, nbytes)  # miDOUBLE
    matrix = struct.pack("<II", 14, len(header) + nbytes) + header  # miMATRIX
    stream = b"".join(zlib_zeros(matrix, nbytes))
    text = b"MATLAB 5.0 MAT-file, written by simvodis-data's hostile-file generator".ljust(116, b" ")
    data = text + bytes(8) + struct.pack("<H", 0x0100) + b"IM" + struct.pack("<II", 15, len(stream)) + stream
    path = Path(path)
    path.write_bytes(data)
    return path


def write_nyu_labeled_bomb(path: str | Path, size: tuple[int, int] = (640, 480), chunk_frames: int = 1,
                           frames: int = 1449) -> Path:
    """nyu_depth_v2_labeled.mat's two arrays, declared only (a 2 kB file): frames of `size`, stored in chunks of
    `chunk_frames` frames (each read of one frame inflates a whole chunk)."""
    W, H = size
    with h5py.File(path, "w") as f:
        f.create_dataset("images", (frames, 3, W, H), np.uint8, chunks=(chunk_frames, 3, min(W, 4096), min(H, 4096)))
        f.create_dataset("depths", (frames, W, H), np.float64, chunks=(chunk_frames, min(W, 4096), min(H, 4096)))
    return Path(path)


def write_sens_bomb(path: str | Path, color_size: tuple[int, int] = (8000, 8000),
                    depth_size: tuple[int, int] = (8000, 8000)) -> Path:
    """A one-frame .sens whose header sizes and depth blob (zlib of zeros) ask for gigabytes a frame: 8000x8000
    colour and depth need over 6 GiB to register, in ~125 kB."""
    depth = b"".join(zlib_zeros(b"", depth_size[0] * depth_size[1] * 2))
    frame = sens_frame(np.eye(4), 1, 1, b"\xff\xd8\xff\xd9", depth)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(sens_header(K_COLOR, K_DEPTH, color_size, depth_size, 1) + frame)
    return path


def write_sens_of_empty_frames(path: str | Path, frames: int = 1_000_000) -> Path:
    """A .sens of ScanNet's sizes whose `frames` frames hold no colour and no depth: 96 bytes each (96 MB)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = np.zeros(frames, [("pose", "<f4", (16,)), ("t", "<u8", (2,)), ("bytes", "<u8", (2,))])
    record["pose"] = np.eye(4, dtype="<f4").ravel()
    record["t"] = np.arange(1, frames + 1)[:, None]  # increasing colour and depth times; no blobs at all
    path.write_bytes(sens_header(K_COLOR, K_DEPTH, COLOR_SIZE, DEPTH_SIZE, frames) + record.tobytes())
    return path


# --- every hostile input, ready for the CLI ----------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """One hostile input: what it is, the `ingest` arguments that read it, the file the error must name and
    what the error must say."""

    what: str
    args: tuple[str, ...]
    names: str
    says: str


def _tum_around(root: Path, rgb: bytes | None = None, depth: bytes | None = None) -> Path:
    """A three-frame freiburg1 sequence whose first colour (or depth) image is the given file's bytes."""
    seq = root / "rgbd_dataset_freiburg1_hostile"
    for sub in ("rgb", "depth"):
        (seq / sub).mkdir(parents=True, exist_ok=True)
    ok_rgb = cv2.imencode(".png", np.zeros((480, 640, 3), np.uint8))[1].tobytes()
    ok_depth = cv2.imencode(".png", np.full((480, 640), 5000, np.uint16))[1].tobytes()
    times = [1305031102.0 + k / 30 for k in range(3)]
    for k, t in enumerate(times):
        (seq / "rgb" / f"{t:.6f}.png").write_bytes(rgb if k == 0 and rgb is not None else ok_rgb)
        (seq / "depth" / f"{t:.6f}.png").write_bytes(depth if k == 0 and depth is not None else ok_depth)
    for name, sub in (("rgb.txt", "rgb"), ("depth.txt", "depth")):
        (seq / name).write_text(f"# {name}\n" + "".join(f"{t:.6f} {sub}/{t:.6f}.png\n" for t in times))
    (seq / "groundtruth.txt").write_text("".join(f"{t - 0.04 + 0.01 * k:.4f} 0 0 0 0 0 0 1\n"
                                                 for t in times[:1] for k in range(12)))
    return seq


def craft_all(root: str | Path) -> dict[str, Case]:
    """Write every hostile input under `root`; by name, how to ingest it and what the refusal must say."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    cases = {}
    big = write_png_bomb(root / "png8g.png", (32768, 32768), 16, 4)
    seq = _tum_around(root / "png8g", depth=big.read_bytes())
    cases["png-8gib"] = Case("PNG 32768x32768 16-bit RGBA as a TUM depth image (8 GiB of pixels)",
                             ("tum", str(seq)), "depth/", "larger than allowed")
    gray = write_png_bomb(root / "png256m.png", (16000, 16000))
    seq = _tum_around(root / "png256m", rgb=gray.read_bytes())
    cases["png-256mb"] = Case("PNG 16000x16000 grey as a TUM colour image (256 MB of pixels, 1.7 GB decoded)",
                              ("tum", str(seq)), "rgb/", "larger than allowed")
    small = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))[1].tobytes()
    seq = _tum_around(root / "jpeg", rgb=jpeg_claiming(small, (30000, 30000)))
    cases["jpeg-claims"] = Case("JPEG whose frame header claims 30000x30000, as a TUM colour image",
                                ("tum", str(seq)), "rgb/", "larger than allowed")
    seq = _tum_around(root / "text")
    with open(seq / "rgb.txt", "r+b") as f:
        f.truncate(1 << 30)  # a sparse GiB: free to write, a GiB to read
    cases["text-1gib"] = Case("rgb.txt of 1 GiB", ("tum", str(seq)), "rgb.txt", "larger than any such file")
    mat = write_nyu_labeled_bomb(root / "nyu_big.mat", (12000, 12000))
    cases["nyu-labeled-size"] = Case("NYU labeled .mat declaring 12000x12000 frames", ("nyu", str(mat)),
                                     "nyu_big.mat", "640x480")
    mat = write_nyu_labeled_bomb(root / "nyu_chunks.mat", (640, 480), chunk_frames=512)
    cases["nyu-labeled-chunks"] = Case("NYU labeled .mat chunked 512 frames a chunk (1.7 GB inflated a frame read)",
                                       ("nyu", str(mat)), "nyu_chunks.mat", "chunked")
    sens = write_sens_bomb(root / "bomb" / "scene0000_00.sens")
    cases["sens-sizes"] = Case(".sens declaring 8000x8000 colour and depth (> 6 GiB to register a frame)",
                               ("scannet", str(sens)), "scene0000_00.sens", "implausible header")
    sens = write_sens_of_empty_frames(root / "empty" / "scene0001_00.sens")
    cases["sens-empty"] = Case(".sens of 1,000,000 empty frames (96 MB)", ("scannet", str(sens)),
                               "scene0001_00.sens", "header promises")
    make3d = root / "make3d"
    (make3d / "Test134").mkdir(parents=True)
    (make3d / "Gridlaserdata").mkdir()
    cv2.imwrite(str(make3d / "Test134" / "img-x.jpg"), np.zeros((64, 48, 3), np.uint8))
    mat = write_mat5_bomb(make3d / "Gridlaserdata" / "depth_sph_corr-x.mat")
    cases["make3d-mat"] = Case("Make3D depth .mat of 4 MB inflating to 4.3 GB", ("make3d", str(make3d)),
                               "depth_sph_corr-x.mat", "inflates")
    return cases


@dataclass(frozen=True)
class Measured:
    code: int
    stderr: str
    seconds: float
    peak_rss: int  # bytes, of the ingest process itself


# The CLI, reporting its own peak RSS (VmHWM of its address space) on the fd argv[1] names as it exits. The child's rusage will
# not do: Linux carries the parent's RSS at fork into the child's ru_maxrss across exec, so a child of a 1.1 GB
# pytest process "peaked" at 1.1 GB whatever it did.
_PEAK_REPORTING_CLI = """
import atexit, os, runpy, sys
def report():
    with open('/proc/self/status') as f:
        os.write(fd, next(l.split()[1] for l in f if l.startswith('VmHWM:')).encode())
fd = int(sys.argv.pop(1))
atexit.register(report)
sys.argv = ['simvodis-data', *sys.argv[1:]]
runpy.run_module('simvodis_data.pipeline.cli', run_name='__main__', alter_sys=True)
"""


def measure_ingest(args: tuple[str, ...], out: str | Path, memory_limit: int = 4 << 30) -> Measured:
    """`simvodis-data ingest ARGS --out OUT` in a fresh process (address space capped at `memory_limit`, so a
    regression fails instead of eating the machine): exit code, stderr, wall seconds, its own peak RSS (the
    limit itself if it died without saying)."""
    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (memory_limit, memory_limit))

    read, write = os.pipe()
    with tempfile.TemporaryFile() as err, os.fdopen(read, "rb") as peak:
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-c", _PEAK_REPORTING_CLI, str(write), "ingest", *args, "--out",
                                 str(out), "--quiet"], stdout=subprocess.DEVNULL, stderr=err, preexec_fn=cap,
                                pass_fds=(write,))
        os.close(write)
        code = proc.wait()
        seconds = time.perf_counter() - t0
        reported = peak.read()
        err.seek(0)
        return Measured(code, err.read().decode(errors="replace"), seconds,
                        int(reported) * 1024 if reported else memory_limit)
