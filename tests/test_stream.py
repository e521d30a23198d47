"""TripletStream: exactly once per epoch over ranks and workers, determinism, resume (also elastic, in a new
process), flip geometry, jitter semantics, DataLoader workers under spawn, two-process DDP, corrupt shards."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import zarr
from hypothesis import given, settings, strategies as st
from zarr.codecs import Crc32cCodec, ZstdCodec

from pipeline import augment
from pipeline.stream import (ShardError, TripletStream, epoch_order, rank_count, worker_positions)

ROOT = Path(__file__).resolve().parents[1]


def write_mix(root: Path, frames: np.ndarray, K: np.ndarray, S: int, environments=None) -> Path:
    """A mix folder written straight from the contract in docs/FORMAT.md ("Mix folder")."""
    M, _, H, W, _ = frames.shape
    root.mkdir(parents=True, exist_ok=True)
    group = zarr.open_group(str(root / "triplets.zarr"), mode="w")
    rgb = group.create_array("rgb", shape=frames.shape, dtype="uint8", chunks=(1, 3, H, W, 3),
                             shards=(S, 3, H, W, 3), compressors=[ZstdCodec(level=1), Crc32cCodec()],
                             attributes={"shard_triplets": S})
    rgb[:] = frames
    group.create_array("K", shape=(M, 3, 3), dtype="float32", chunks=(S, 3, 3))[:] = K
    env = environments or ["indoor"] * M
    pq.write_table(pa.table({"index": np.arange(M), "dataset": ["gen"] * M, "sequence": ["s"] * M,
                             "prev": np.arange(M), "center": np.arange(M) + 1, "next": np.arange(M) + 2,
                             "environment": env, "shard": np.arange(M) // S}), root / "manifest.parquet")
    (root / "mix.json").write_text(json.dumps({"recipe": "test", "seed": 0, "triplets": M, "shard_triplets": S,
                                               "size": [W, H]}))
    return root


def random_mix(root: Path, M: int, S: int, H: int = 12, W: int = 16, seed: int = 0):
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (M, 3, H, W, 3), dtype=np.uint8)
    K = np.tile(np.array([[20, 0, 7.5], [0, 20, 5.5], [0, 0, 1]], np.float32), (M, 1, 1))
    K[:, 0, 0] += np.arange(M)  # a K per row, to check each sample carries its own
    return write_mix(root, frames, K, S), frames, K


@pytest.fixture(scope="session")
def mix(tmp_path_factory):
    """23 triplets in shards of 4 (the last one short)."""
    return random_mix(tmp_path_factory.mktemp("mix") / "a", 23, 4)


@pytest.fixture(scope="session")
def tiny_mix(tmp_path_factory):
    """5 triplets in one shard: fewer shards than ranks x workers."""
    return random_mix(tmp_path_factory.mktemp("mix") / "tiny", 5, 8, seed=1)


def loader_order(triplets, start, rank, world, drop_last, workers, batch):
    """The positions a DataLoader hands out, in order: batches from the workers in turn (in_order=True)."""
    per = [list(worker_positions(triplets, start, rank, world, drop_last, w, max(workers, 1), batch))
           for w in range(max(workers, 1))]
    batches = [[p[i:i + batch] for i in range(0, len(p), batch)] for p in per]
    out, k = [], 0
    while any(batches):
        w = k % len(batches)
        if batches[w]:  # an exhausted worker is skipped
            out.extend(batches[w].pop(0))
        k += 1
    return out, sum(-(-len(p) // batch) for p in per)


@settings(max_examples=300, deadline=None)
@given(M=st.integers(0, 60), S=st.integers(1, 9), world=st.integers(1, 3), workers=st.integers(0, 3),
       batch=st.integers(1, 4), window=st.integers(1, 3), drop_last=st.booleans(), data=st.data())
def test_plan_exactly_once(M, S, world, workers, batch, window, drop_last, data):
    start = data.draw(st.integers(0, M))
    order = epoch_order(M, S, seed=3, epoch=1, shuffle_shards=window)
    assert sorted(order.tolist()) == list(range(M))
    seen, counts, batches = [], [], []
    for rank in range(world):
        pos, nb = loader_order(M, start, rank, world, drop_last, workers, batch)
        # the loader yields the rank's positions in order, so "n consumed" is a prefix
        assert pos == list(range(start + rank, start + rank + world * len(pos), world))
        counts.append(len(pos))
        batches.append(nb)
        seen += [p for p in pos if p < M]
    assert len(set(counts)) == 1 and len(set(batches)) == 1  # DDP never waits on a rank
    assert counts[0] == rank_count(M, start, world, drop_last)
    assert len(seen) == len(set(seen))
    if drop_last:
        assert set(seen) <= set(range(start, M)) and M - start - len(seen) <= world - 1
    else:
        assert sorted(seen) == list(range(start, M))


def collect(ds: TripletStream, workers: int) -> list[dict]:
    return [s for w in range(max(workers, 1)) for s in ds._iter_worker(w, max(workers, 1))]


@settings(max_examples=25, deadline=None)
@given(world=st.integers(1, 3), workers=st.integers(0, 3), batch=st.integers(1, 3), epoch=st.integers(0, 3),
       drop_last=st.booleans(), which=st.sampled_from(["mix", "tiny"]))
def test_stream_exactly_once(mix, tiny_mix, world, workers, batch, epoch, drop_last, which):
    path, frames, K = mix if which == "mix" else tiny_mix
    rows, pads = [], 0
    for rank in range(world):
        ds = TripletStream(path, seed=5, augment=False, rank=rank, world_size=world, batch_size=batch,
                           drop_last=drop_last)
        ds.set_epoch(epoch)
        samples = collect(ds, workers)
        assert len(samples) == len(ds)
        for s in samples:
            i = int(s["index"])
            np.testing.assert_array_equal(s["frames"].numpy(), frames[i].transpose(0, 3, 1, 2))
            np.testing.assert_array_equal(s["K"].numpy(), K[i])
            np.testing.assert_allclose(s["inv_K"].numpy() @ K[i], np.eye(3), atol=1e-5)
            if s["pad"]:
                pads += 1
            else:
                rows.append(i)
    M = len(frames)
    assert len(rows) == len(set(rows))
    if drop_last:
        assert pads == 0 and M - len(rows) <= world - 1
    else:
        assert sorted(rows) == list(range(M)) and pads == -M % world


def test_order_is_a_function_of_seed_and_epoch(mix):
    path, frames, _ = mix
    M, S = len(frames), 4
    a = epoch_order(M, S, 0, 0)
    np.testing.assert_array_equal(a, epoch_order(M, S, 0, 0))
    assert not np.array_equal(a, epoch_order(M, S, 0, 1))
    assert not np.array_equal(a, epoch_order(M, S, 1, 0))
    np.testing.assert_array_equal(epoch_order(M, S, 0, 0, shuffle=False), np.arange(M))
    # two levels: each window of 2 shards' worth of positions draws from 2 shards only
    big = epoch_order(1000, 10, 0, 0, shuffle_shards=2)
    for i in range(0, 1000, 20):
        assert len(set(big[i:i + 20] // 10)) == 2
    ds = TripletStream(path, seed=0, rank=1, world_size=2)
    first = [int(s["index"]) for s in ds]
    assert first == [int(s["index"]) for s in ds]
    ds.set_epoch(1)
    assert first != [int(s["index"]) for s in ds]


def test_augmentation_is_seeded_and_balanced():
    assert augment.draw(1, 2, 3) == augment.draw(1, 2, 3)
    draws = [augment.draw(0, 0, i) for i in range(400)]
    assert 160 < sum(d.flip for d in draws) < 240 and 160 < sum(d.jitter for d in draws) < 240
    assert all(0.8 <= d.brightness <= 1.2 and -0.1 <= d.hue <= 0.1 for d in draws)
    assert len({d.order for d in draws}) > 12


def test_jitter_matches_torchvision():
    import torchvision.transforms.functional as TF

    rng = np.random.default_rng(0)
    base = cv2_smooth(rng, (3, 48, 64, 3))
    ops = [TF.adjust_brightness, TF.adjust_contrast, TF.adjust_saturation, TF.adjust_hue]
    for k in range(12):
        p = augment.draw(7, 0, k)
        ours = augment.jitter(base, p)
        for i in range(3):  # the same parameters for each frame of the triplet
            np.testing.assert_array_equal(ours[i], augment.jitter(base[i:i + 1], p)[0])
        ref = torch.from_numpy(base.transpose(0, 3, 1, 2).copy()).float() / 255  # torchvision's exact path
        for op in p.order:
            ref = torch.stack([ops[op](f, (p.brightness, p.contrast, p.saturation, p.hue)[op]) for f in ref])
        diff = np.abs(ours - ref.numpy().transpose(0, 2, 3, 1) * 255)
        assert diff.mean() < 1.5 and np.percentile(diff, 99) <= 6, (p, diff.mean(), diff.max())
    assert np.abs(augment.jitter(base, augment.draw(7, 0, 0)).astype(int) - base).mean() > 2


def cv2_smooth(rng, shape):
    """Smooth colour images (upsampled noise): jitter differences show on them as on photographs."""
    import cv2

    n, H, W, _ = shape
    small = rng.uniform(0, 255, (n, H // 8, W // 8, 3)).astype(np.float32)
    return np.stack([np.clip(cv2.resize(s, (W, H), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)
                     for s in small])


@pytest.fixture(scope="session")
def scene_mix(tmp_path_factory):
    """One rendered triplet (known poses and depth) stored 8 times, K off-centre so a wrong cx shows."""
    from pipeline.scenegen.render import indoor_path, render, room_scene

    W, H = 128, 48
    K = np.array([[70.0, 0, 50.0], [0, 70.0, 20.0], [0, 0, 1]])
    poses = indoor_path(np.array([1.0, 1.6, 2.2]))
    scene = room_scene(0)
    shots = [render(scene, K, (W, H), c2w) for c2w in poses]
    frames = np.stack([np.stack([rgb for rgb, _ in shots])] * 8)
    path = write_mix(tmp_path_factory.mktemp("scene") / "mix", frames, np.tile(K, (8, 1, 1)), 4)
    return path, poses, shots[1][1], K


def test_flip_keeps_geometry(scene_mix):
    from pipeline.warp import photometric_error, warp_into

    path, poses, depth, K0 = scene_mix

    def error(frames, depth, K, poses):
        errs = [photometric_error(frames[1], *warp_into(frames[i], depth, K, poses[1], poses[i])) for i in (0, 2)]
        return float(np.mean(errs))

    seen = set()
    for s in TripletStream(path, seed=0, augment=True):
        p = augment.draw(0, 0, int(s["index"]))
        if p.jitter:
            continue
        frames = s["frames"].numpy().transpose(0, 2, 3, 1)
        K = s["K"].numpy().astype(np.float64)
        if p.flip:
            np.testing.assert_allclose(K[0, 2], 128 - 1 - K0[0, 2])
            mirrored = [augment.flip_pose(c2w) for c2w in poses]
            assert error(frames, depth[:, ::-1], K, mirrored) < 3.0
            assert error(frames, depth[:, ::-1], K0, mirrored) > 8.0  # cx not mirrored: caught
            assert error(frames, depth[:, ::-1], K, poses) > 8.0  # pose not mirrored: caught
        else:
            assert error(frames, depth, K, poses) < 3.0
        seen.add(p.flip)
    assert seen == {True, False}


RESUME = textwrap.dedent("""
    import hashlib, json, sys
    from pipeline.stream import TripletStream
    path, state = sys.argv[1], json.loads(sys.argv[2])
    out = {}
    for world in (2, 3):
        got = []
        for rank in range(world):
            ds = TripletStream(path, seed=11, augment=True, rank=rank, world_size=world)
            ds.load_state_dict(state)
            ds.set_epoch(state["epoch"])  # a trainer's loop calls it again: the resume must survive
            got += [[int(s["index"]), bool(s["pad"]), hashlib.sha256(s["frames"].numpy().tobytes()).hexdigest()]
                    for s in ds]
        out[world] = got
    print(json.dumps(out))
""")


def test_resume_in_new_process_same_and_other_world(mix):
    path, frames, _ = mix
    import hashlib

    digest = {}
    consumed = []
    states = []
    for rank in range(2):
        ds = TripletStream(path, seed=11, augment=True, rank=rank, world_size=2)
        ds.set_epoch(2)
        it = iter(ds)
        for _ in range(5):  # 5 of this rank's 12
            s = next(it)
            consumed.append(int(s["index"]))
        states.append(ds.state_dict())
        full = TripletStream(path, seed=11, augment=True, rank=rank, world_size=2)
        full.set_epoch(2)
        digest.update({int(s["index"]): hashlib.sha256(s["frames"].numpy().tobytes()).hexdigest() for s in full})
    assert states[0] == states[1] and states[0]["position"] == 10
    result = subprocess.run([sys.executable, "-c", RESUME, str(path), json.dumps(states[0])], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    for world, got in json.loads(result.stdout).items():
        rest = [i for i, pad, _ in got if not pad]
        assert sorted(consumed + rest) == list(range(len(frames))), world
        assert all(digest[i] == d for i, _, d in got)  # augmented exactly as an uninterrupted run


def test_dataloader_spawn_workers_and_consumed(mix):
    path, frames, _ = mix
    ds = TripletStream(path, seed=4, augment=True, batch_size=3)
    loader = torch.utils.data.DataLoader(ds, batch_size=3, num_workers=2, multiprocessing_context="spawn")
    first = []
    for k, batch in enumerate(loader):
        assert batch["frames"].dtype == torch.uint8 and batch["frames"].shape == (3, 3, 3, 12, 16)
        assert batch["K"].dtype == torch.float32 and batch["index"].dtype == torch.int64
        first += batch["index"].tolist()
        if k == 2:
            break
    order = epoch_order(len(frames), 4, 4, 0)
    assert first == order[:9].tolist()  # the loader hands out the rank's positions in order
    resumed = TripletStream(path, seed=4, augment=True, batch_size=3)
    resumed.load_state_dict(ds.state_dict(consumed=9))
    assert sorted(first + [int(s["index"]) for s in resumed]) == list(range(len(frames)))


def test_fsspec_url(mix):
    path, frames, _ = mix
    ds = TripletStream(f"file://{path}", shuffle=False)
    assert [int(s["index"]) for s in ds] == list(range(len(frames)))


def test_state_checks(mix, tmp_path):
    path, _, _ = mix
    ds = TripletStream(path, seed=1)
    with pytest.raises(ValueError, match="seed"):
        TripletStream(path, seed=2).load_state_dict(ds.state_dict())
    assert ds.state_dict(consumed=10**6)["position"] == 23
    (tmp_path / "triplets.zarr").mkdir()
    with pytest.raises(FileNotFoundError, match="mix.json"):
        TripletStream(tmp_path)


def _ddp_rank(rank: int, world: int, path: str, init: str, out: str) -> None:
    import torch.distributed as dist
    from datetime import timedelta

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world, timeout=timedelta(seconds=60))
    ds = TripletStream(path, seed=9, augment=True, batch_size=4)
    seen = []
    for batch in torch.utils.data.DataLoader(ds, batch_size=4):
        dist.all_reduce(torch.ones(1))  # a rank with fewer batches would leave the other waiting here
        seen += [[int(i), bool(p)] for i, p in zip(batch["index"], batch["pad"])]
    gathered = [None] * world
    dist.all_gather_object(gathered, seen)
    if rank == 0:
        Path(out).write_text(json.dumps(gathered))
    dist.destroy_process_group()


def test_ddp_two_processes(mix, tmp_path):
    path, frames, _ = mix
    out = tmp_path / "ranks.json"
    torch.multiprocessing.spawn(_ddp_rank, args=(2, str(path), f"file://{tmp_path / 'rendezvous'}", str(out)),
                                nprocs=2, join=True)
    ranks = json.loads(out.read_text())
    rows = [set(i for i, pad in r if not pad) for r in ranks]
    assert len(ranks[0]) == len(ranks[1]) == 12
    assert not rows[0] & rows[1]
    manifest = pq.read_table(path / "manifest.parquet")["index"].to_pylist()
    assert sorted(rows[0] | rows[1]) == sorted(manifest)


@pytest.mark.parametrize("damage", ["truncate", "garble", "remove"])
def test_corrupt_shard_names_shard_and_row(mix, tmp_path, damage):
    path, _, _ = mix
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    shard = bad / "triplets.zarr" / "rgb" / "c" / "2" / "0" / "0" / "0" / "0"
    size = shard.stat().st_size
    if damage == "truncate":
        os.truncate(shard, size // 2)
    elif damage == "garble":
        with open(shard, "r+b") as f:
            f.seek(size // 3)
            f.write(bytes(200))
    else:
        shard.unlink()
    with pytest.raises(ShardError, match=r"rgb/c/2/0/0/0/0: shard 2 \(rows 8-11\) .* reading row (8|9|10|11)"):
        list(TripletStream(bad, shuffle=False))


def test_corrupt_shard_in_worker_raises(mix, tmp_path):
    path, _, _ = mix
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    os.truncate(bad / "triplets.zarr" / "rgb" / "c" / "0" / "0" / "0" / "0" / "0", 100)
    loader = torch.utils.data.DataLoader(TripletStream(bad), batch_size=2, num_workers=1,
                                         multiprocessing_context="spawn", timeout=60)
    with pytest.raises(Exception, match=r"shard 0 \(rows 0-3\)"):
        list(loader)
