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
from zarr.codecs import BloscCodec, Crc32cCodec, GzipCodec, ZstdCodec

from simvodis_data.pipeline.stream import augment
from simvodis_data.pipeline.stream.loader import ShardError, TripletStream, epoch_order, rank_count, worker_positions

ROOT = Path(__file__).resolve().parents[1]


def write_mix(root: Path, frames: np.ndarray, K: np.ndarray, S: int, environments=None, compressors=None) -> Path:
    """A mix folder written straight from the contract in docs/FORMAT.md ("Mix folder")."""
    M, _, H, W, _ = frames.shape
    root.mkdir(parents=True, exist_ok=True)
    group = zarr.open_group(str(root / "triplets.zarr"), mode="w")
    rgb = group.create_array("rgb", shape=frames.shape, dtype="uint8", chunks=(1, 3, H, W, 3),
                             shards=(S, 3, H, W, 3), compressors=[ZstdCodec(level=1), Crc32cCodec()] if compressors is None else compressors,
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


def _torchvision_jitter(base: np.ndarray, p) -> tuple[np.ndarray, bool]:
    """torchvision's float path (clamping after each step) on 0..255 values, and whether any step clamped."""
    import torchvision.transforms.functional as TF

    ops = [TF.adjust_brightness, TF.adjust_contrast, TF.adjust_saturation, TF.adjust_hue]
    ref = torch.from_numpy(base.transpose(0, 3, 1, 2).copy()).float() / 255
    clamped = False
    for op in p.order:
        ref = torch.stack([ops[op](f, (p.brightness, p.contrast, p.saturation, p.hue)[op]) for f in ref])
        clamped |= bool(ref.min() <= 0 or ref.max() >= 1)
    return ref.numpy().transpose(0, 2, 3, 1) * 255, clamped


def test_jitter_matches_torchvision():
    """Brightness, contrast and saturation (hue forced to 0) are torchvision's to within a grey level wherever no
    step of torchvision's clamps; where steps clamp (we clamp once, at the end) the difference stays small."""
    import dataclasses

    rng = np.random.default_rng(0)
    full = cv2_smooth(rng, (3, 48, 64, 3))
    mid = (64 + full // 2).astype(np.uint8)  # 64..191: no step of any draw leaves 0..255
    means = []
    for k in range(16):
        p = dataclasses.replace(augment.draw(7, 0, k), hue=0.0)
        ours = augment.jitter(mid, p)
        for i in range(3):  # the same parameters for each frame of the triplet
            np.testing.assert_array_equal(ours[i], augment.jitter(mid[i:i + 1], p)[0])
        ref, clamped = _torchvision_jitter(mid, p)
        assert not clamped
        diff = np.abs(ours - ref)
        assert diff.max() <= 1.0, (p, diff.max())  # rounding to uint8 and cv2.transform's fixed point
        ours, (ref, _) = augment.jitter(full, p), _torchvision_jitter(full, p)
        means.append(np.abs(ours - ref).mean())
        assert means[-1] < 2.5, (p, means[-1])  # full range: clamped highlights differ, the rest does not
    assert np.mean(means) < 0.6
    assert np.abs(augment.jitter(full, augment.draw(7, 0, 0)).astype(int) - full).mean() > 2  # visible


def _circular_hue(rgb: np.ndarray) -> np.ndarray:
    rgb = rgb.astype(np.float64)
    return np.arctan2(np.sqrt(3) * (rgb[..., 1] - rgb[..., 2]), 2 * rgb[..., 0] - rgb[..., 1] - rgb[..., 2])


def test_hue_is_a_chroma_rotation_keeping_luma():
    """Hue rotates chroma about the grey axis by hue x 2 pi and keeps luma Y (not torchvision's HSV shift)."""
    import dataclasses

    for h in (-0.25, 1 / 3, 0.1):
        M = augment.hue_matrix(h)
        np.testing.assert_allclose(augment.GREY @ M, augment.GREY, atol=1e-12)  # luma kept
        np.testing.assert_allclose(M @ np.ones(3), np.ones(3), atol=1e-12)  # grey stays grey
    # a third of a turn takes red's chroma to green's and green's to blue's, as HSV's hue does
    C = augment.YC[1:]
    np.testing.assert_allclose(C @ augment.hue_matrix(1 / 3), C[:, [1, 2, 0]], atol=1e-12)
    # on uint8 frames, through jitter (brightness, contrast, saturation 1: only the hue step acts)
    colours = np.array([[180, 100, 60], [60, 160, 90], [90, 80, 170], [150, 90, 140], [128, 128, 128]], np.uint8)
    frames = np.repeat(np.repeat(colours[None, :, None], 4, axis=2), 3, axis=0)  # (3, 5, 4, 3): 3 equal frames
    for h in (0.1, -0.1, 0.04):
        p = dataclasses.replace(augment.draw(0, 0, 0), jitter=True, brightness=1.0, contrast=1.0, saturation=1.0,
                                hue=h)
        out = augment.jitter(frames, p)
        assert all(np.array_equal(out[0], out[i]) for i in (1, 2))  # same parameters for the three frames
        y_in, y_out = frames.astype(float) @ augment.GREY, out.astype(float) @ augment.GREY
        assert np.abs(y_out - y_in).max() <= 1.0  # luma kept, to uint8 rounding
        turn = (_circular_hue(out) - _circular_hue(frames) + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(turn[:, :4], 2 * np.pi * h, atol=np.radians(1.0))  # the chromatic colours
        np.testing.assert_array_equal(out[:, 4], frames[:, 4])  # grey untouched
        assert np.abs(out.astype(int) - frames).mean() > 5  # a visible change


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
    from simvodis_data.pipeline.fixtures.render import indoor_path, render, room_scene

    W, H = 256, 96  # the smallest size at which the scene's texture is not aliased
    K = np.array([[140.0, 0, 80.0], [0, 140.0, 40.0], [0, 0, 1]])
    poses = indoor_path(np.array([2.0, 2.1, 2.2]))
    scene = room_scene(0)
    shots = [render(scene, K, (W, H), c2w) for c2w in poses]
    frames = np.stack([np.stack([rgb for rgb, _ in shots])] * 8)
    path = write_mix(tmp_path_factory.mktemp("scene") / "mix", frames, np.tile(K, (8, 1, 1)), 4)
    return path, poses, shots[1][1], K


def test_flip_keeps_geometry(scene_mix):
    from warping import photometric_error, warp_into

    path, poses, depth, K0 = scene_mix

    def error(frames, depth, K, poses):
        errs = [photometric_error(frames[1], *warp_into(frames[i], depth, K, poses[1], poses[i])) for i in (0, 2)]
        return float(np.mean(errs))

    unflipped = TripletStream(path, augment=False).__iter__().__next__()["frames"].numpy().transpose(0, 2, 3, 1)
    plain = error(unflipped, depth, K0, poses)
    assert plain < 5.0  # the stored geometry itself passes
    seen = set()
    for s in TripletStream(path, seed=0, augment=True):
        p = augment.draw(0, 0, int(s["index"]))
        if p.jitter:
            continue
        frames = s["frames"].numpy().transpose(0, 2, 3, 1)
        K = s["K"].numpy().astype(np.float64)
        if p.flip:
            np.testing.assert_allclose(K[0, 2], 256 - 1 - K0[0, 2])
            mirrored = [augment.flip_pose(c2w) for c2w in poses]
            assert abs(error(frames, depth[:, ::-1], K, mirrored) - plain) < 0.1
            assert error(frames, depth[:, ::-1], K0, mirrored) > 2 * plain  # cx not mirrored: caught
            assert error(frames, depth[:, ::-1], K, poses) > 5 * plain  # pose not mirrored: caught
        else:
            assert abs(error(frames, depth, K, poses) - plain) < 0.1
        seen.add(p.flip)
    assert seen == {True, False}


RESUME = textwrap.dedent("""
    import hashlib, json, sys
    from simvodis_data.pipeline.stream.loader import TripletStream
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_dataloader_spawn_workers_and_consumed(mix):
    path, frames, _ = mix
    ds = TripletStream(path, seed=4, augment=True, batch_size=3)
    loader = ds.loader(num_workers=2)  # batch_size 3, spawn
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


@pytest.mark.slow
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


@pytest.mark.parametrize("codecs, native", [
    ([BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle"), Crc32cCodec()], True),  # pipeline/mix/'s
    ([], True),  # uncompressed, no checksum
    ([GzipCodec(level=1), Crc32cCodec()], False),  # not a chain pipeline/storage/shards.py decodes: read through Zarr
])
def test_every_codec_chain_streams_the_stored_frames(tmp_path, codecs, native):
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (9, 3, 12, 16, 3), dtype=np.uint8)
    frames[4] = 0  # equal to the fill value: Zarr leaves the chunk out of the shard
    K = np.tile(np.array([[20, 0, 7.5], [0, 20, 5.5], [0, 0, 1]], np.float32), (9, 1, 1))
    ds = TripletStream(write_mix(tmp_path / "m", frames, K, 4, compressors=codecs), shuffle=False)
    got = list(ds)
    layout = ds._reader.layout  # None: read through Zarr
    assert (layout is not None) == native
    assert not native or (layout.compressor is None) == (codecs == [])
    np.testing.assert_array_equal(np.stack([g["frames"].permute(0, 2, 3, 1).numpy() for g in got]), frames)


def copy_of(mix, tmp_path) -> Path:
    """A copy of the mix fixture to damage."""
    shutil.copytree(mix[0], tmp_path / "bad")
    return tmp_path / "bad"


@pytest.mark.parametrize("damage", ["truncate", "garble", "remove"])
def test_corrupt_shard_names_shard_and_row(mix, tmp_path, damage):
    bad = copy_of(mix, tmp_path)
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
    with pytest.raises(ShardError, match=r"rgb/c/2/0/0/0/0: shard 2 \(rows 8-11\): row (8|9|10|11) cannot be read: the file"):
        list(TripletStream(bad, shuffle=False))


def test_missing_K_chunk_is_an_error(mix, tmp_path):
    bad = copy_of(mix, tmp_path)
    (bad / "triplets.zarr" / "K" / "c" / "1" / "0" / "0").unlink()
    with pytest.raises(ShardError, match=r"K: row 4 holds no valid K .* reading row 4"):
        list(TripletStream(bad, shuffle=False))


@pytest.mark.slow
def test_corrupt_shard_in_worker_raises(mix, tmp_path):
    bad = copy_of(mix, tmp_path)
    os.truncate(bad / "triplets.zarr" / "rgb" / "c" / "0" / "0" / "0" / "0" / "0", 100)
    loader = torch.utils.data.DataLoader(TripletStream(bad), batch_size=2, num_workers=1,
                                         multiprocessing_context="spawn", timeout=60)
    with pytest.raises(Exception, match=r"shard 0 \(rows 0-3\)"):
        list(loader)


@pytest.fixture(scope="session")
def tum_mix(tum_store, tmp_path_factory):
    """A mix made by pipeline/mix/ from the generated TUM store (640x192), shards of 8."""
    from simvodis_data.pipeline.mix import mix

    root = tmp_path_factory.mktemp("tum_mix")
    (root / "t.toml").write_text('name = "t"\n[[source]]\ndataset = "tum"\n')
    mix(root / "t.toml", tum_store.parent, root / "mix", seed=3, scheduler="threads", shard_triplets=8,
        progress=False)
    return root / "mix"


def test_stream_of_a_real_mix_end_to_end(tum_mix, tum_store):
    from simvodis_data.pipeline.storage.store import read_depth
    from warping import photometric_error, warp_into

    manifest = pq.read_table(tum_mix / "manifest.parquet").to_pandas()
    store = zarr.open_group(str(tum_store / "store.zarr"), mode="r")
    rows, checked = [], set()
    for rank in range(2):
        for s in TripletStream(tum_mix, seed=1, augment=True, rank=rank, world_size=2):
            i = int(s["index"])
            rows += [] if s["pad"] else [i]
            p = augment.draw(1, 0, i)
            if p.jitter or p.flip in checked:
                continue
            # the source frames, depth and poses of this row, mirrored when the stream flipped it
            m = manifest.iloc[i]
            group = store[m.sequence]
            poses = [group["pose"][int(m[k])] for k in ("prev", "center", "next")]
            depth = read_depth(group, int(m.center))
            frames = s["frames"].numpy().transpose(0, 2, 3, 1)
            stored = np.stack([group["rgb"][int(m[k])] for k in ("prev", "center", "next")])
            np.testing.assert_array_equal(frames, stored[:, :, ::-1] if p.flip else stored)
            K = s["K"].numpy().astype(np.float64)

            def error(poses, depth):
                return np.mean([photometric_error(frames[1], *warp_into(frames[j], depth, K, poses[1], poses[j]))
                                for j in (0, 2)])

            if p.flip:
                unmirrored = error(poses, depth[:, ::-1])
                poses, depth = [augment.flip_pose(c2w) for c2w in poses], depth[:, ::-1]
            err = error(poses, depth)
            assert err < 4.0, (p.flip, err)
            if p.flip:
                assert unmirrored > 2 * err, (err, unmirrored)
            checked.add(p.flip)
    assert checked == {True, False}
    assert sorted(rows) == manifest["index"].tolist()


@pytest.mark.slow
def test_stream_from_s3(mix, s3):
    path, frames, K = mix
    fs, options = s3
    fs.put(str(path), "stream/mix", recursive=True)
    rows = []
    for rank in range(2):
        for s in TripletStream("s3://stream/mix", seed=2, rank=rank, world_size=2, storage_options=options):
            i = int(s["index"])
            np.testing.assert_array_equal(s["frames"].numpy(), frames[i].transpose(0, 3, 1, 2))
            rows += [] if s["pad"] else [i]
    assert sorted(rows) == list(range(len(frames)))
    fs.rm("stream/mix/triplets.zarr/rgb/c/3/0/0/0/0")
    with pytest.raises(ShardError, match=r"shard 3 \(rows 12-15\): row \d+ cannot be read: the file is missing"):
        list(TripletStream("s3://stream/mix", shuffle=False, storage_options=options))


@pytest.mark.parametrize("edit, what", [
    ({"triplets": 2**36}, "triplets is 68719476736, not an integer within 0..67108864"),
    ({"triplets": "23"}, "triplets is '23'"),
    ({"triplets": 23.0}, "triplets is 23.0"),
    ({"shard_triplets": 0}, "shard_triplets is 0"),
    ({"shard_triplets": 2**40}, "shard_triplets is 1099511627776"),
    ({"size": [10**6, 10**6]}, "size is [1000000, 1000000]"),
    ({"size": [16, True]}, "size is [16, True]"),
    ({"size": None}, "size is None"),
    ("{not json", "not valid JSON"),
    ("[1, 2]", "not a JSON object"),
])
def test_mix_json_fields_that_size_allocations_are_refused(mix, tmp_path, edit, what):
    """Issue 16: a crafted mix.json must not make the stream allocate: one line naming the file."""
    from simvodis_data.core.errors import InputError

    bad = copy_of(mix, tmp_path)
    info = json.loads((bad / "mix.json").read_text())
    (bad / "mix.json").write_text(edit if isinstance(edit, str) else json.dumps({**info, **edit}))
    with pytest.raises(InputError) as err:
        TripletStream(bad)
    assert str(err.value).startswith(f"{bad / 'mix.json'}: ") and what in str(err.value)
    assert "\n" not in str(err.value)


HUGE = textwrap.dedent("""
    import json, sys, time
    from simvodis_data.core.errors import InputError
    from simvodis_data.pipeline.stream.loader import TripletStream

    def peak():  # this process's own high-water mark (ru_maxrss would carry the parent's over exec)
        line = next(l for l in open("/proc/self/status") if l.startswith("VmHWM:"))
        return int(line.split()[1]) * 1024

    t0 = time.perf_counter()
    try:
        TripletStream(sys.argv[1])
        print("accepted")
    except InputError as exc:
        print("refused", time.perf_counter() - t0, peak(), exc)
    # Within the bound but not what the store holds: refused when a worker opens it, before the epoch's order
    info = json.load(open(sys.argv[1] + "/mix.json"))
    json.dump({**info, "triplets": 2**26}, open(sys.argv[1] + "/mix.json", "w"))
    try:
        next(iter(TripletStream(sys.argv[1])))
    except ValueError as exc:
        print("store", peak(), exc)
""")


def test_a_mix_json_claiming_2_36_triplets_is_refused_in_bounded_memory(mix, tmp_path):
    bad = copy_of(mix, tmp_path)
    info = json.loads((bad / "mix.json").read_text())
    (bad / "mix.json").write_text(json.dumps({**info, "triplets": 2**36}))
    res = subprocess.run([sys.executable, "-c", HUGE, str(bad)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    first, second = res.stdout.splitlines()
    word, seconds, rss, _ = first.split(" ", 3)
    assert word == "refused" and float(seconds) < 1.0 and int(rss) < 2**30, first  # torch's import is most of it
    word, more, _ = second.split(" ", 2)
    # the epoch's order alone would be 512 MiB: refused before it
    assert word == "store" and "do not hold 67108864 triplets" in second and int(more) - int(rss) < 2**27, second
