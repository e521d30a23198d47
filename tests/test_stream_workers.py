"""TripletStream's DataLoader workers that live across epochs: they take each epoch's order and each resume
point from the trainer through the handshake, exactly as fresh workers would, and stay the same processes."""
from __future__ import annotations

import hashlib
import multiprocessing
import os
import shutil

import pytest

from simvodis_data.pipeline.cli.training import WORKER_GRACE_S
from simvodis_data.core.errors import InputError
from simvodis_data.pipeline.fixtures import processes
from simvodis_data.pipeline.stream.loader import TripletStream
from test_stream import loader_order, random_mix


@pytest.fixture(scope="module")
def mix(tmp_path_factory):
    return random_mix(tmp_path_factory.mktemp("mix") / "p", 23, 4)


def expected(ds: TripletStream, epoch: int, start: int = 0, workers: int = 2) -> list[int]:
    """The rows a DataLoader of fresh workers hands out for this epoch (and resume point), in order."""
    from simvodis_data.pipeline.stream.loader import epoch_order

    order = epoch_order(ds.triplets, ds.shard_triplets, ds.seed, epoch)
    pos, _ = loader_order(ds.triplets, start, ds.rank, ds.world_size, False, workers, ds.batch_size)
    return [int(order[p % ds.triplets]) for p in pos]


def run(loader, stop: int | None = None) -> tuple[list[int], list[str]]:
    rows, digests = [], []
    for k, batch in enumerate(loader):
        rows += batch["index"].tolist()
        digests += [hashlib.sha256(f.numpy().tobytes()).hexdigest() for f in batch["frames"]]
        if stop is not None and k + 1 == stop:
            break
    return rows, digests


def worker_pids(loader) -> list[int]:
    return [w.pid for w in loader._iterator._workers]


@pytest.mark.slow  # spawned workers import torch: ~10 s on the 2-core machine
def test_persistent_workers_take_each_epochs_order(mix):
    path, frames, _ = mix
    ds = TripletStream(path, seed=3, augment=True, batch_size=3, rank=1, world_size=2)
    loader = ds.loader(num_workers=2)
    try:
        pids = None
        for epoch in range(3):
            ds.set_epoch(epoch)
            assert ds.loader(num_workers=2) is loader  # the trainer's per-epoch call reuses the workers
            rows, _ = run(loader)
            assert rows == expected(ds, epoch), epoch
            pids = pids or worker_pids(loader)
            assert worker_pids(loader) == pids  # the same processes: no restart
    finally:
        ds.close()


@pytest.mark.slow
def test_resume_mid_epoch_with_persistent_workers_is_exact(mix):
    path, frames, _ = mix
    fresh = TripletStream(path, seed=8, augment=True, batch_size=3)
    fresh.set_epoch(1)
    whole_rows, whole_digests = run(fresh.loader(num_workers=2, persistent_workers=False))
    digest = dict(zip(whole_rows, whole_digests))

    ds = TripletStream(path, seed=8, augment=True, batch_size=3)
    loader = ds.loader(num_workers=2)
    try:
        run(loader)  # epoch 0 whole: the workers are up and have iterated once
        ds.set_epoch(1)
        first, _ = run(loader, stop=2)  # interrupted after 2 batches
        state = ds.state_dict(consumed=6)
        ds.set_epoch(5)  # the trainer's loop moves on, then a checkpoint is loaded
        ds.load_state_dict(state)
        ds.set_epoch(1)
        rest, rest_digests = run(loader)
        assert first + rest == whole_rows  # the same order as an uninterrupted epoch, every row once
        assert all(digest[r] == d for r, d in zip(rest, rest_digests))  # augmented as uninterrupted
        ds.set_epoch(2)
        assert run(loader)[0] == expected(ds, 2)  # and the next epoch starts from its beginning
    finally:
        ds.close()


@pytest.mark.slow
def test_workers_after_the_parent_opened_the_store(mix):
    path, frames, _ = mix
    ds = TripletStream(path, seed=1, batch_size=4)
    in_process = [int(s["index"]) for s in ds]  # opens the store (zarr's loop, fsspec) in this process
    try:
        rows, _ = run(ds.loader(num_workers=2))
        assert rows == in_process
        ds.close()
        assert ds._loader is None
    finally:
        ds.close()


@pytest.fixture(scope="module")
def mix32(tmp_path_factory):
    """8 random 64x32 triplets in shards of 4: big enough for the resnet18 test network."""
    from test_train import H, W

    return random_mix(tmp_path_factory.mktemp("mix32") / "m", 8, 4, H=H, W=W)[0]


def _train(mix: str, run_dir, **kw) -> None:
    from simvodis_data.pipeline.cli.training import train_from_mix
    from test_train import _config

    train_from_mix(str(mix), _config(run_dir, batch_size=2, epochs=1, device="cpu", **kw), workers=2)


def _only(before: set, grace: float = WORKER_GRACE_S + 30) -> bool:
    """Whether the children alive are `before` again. A worker told to stop that is starved past the loader's
    5 s join gets SIGTERM, which the trainer's workers turn into an alarm of WORKER_GRACE_S: wait that long
    (a worker never told to stop waits for its next index for ever, so this still fails without close())."""
    for p in set(multiprocessing.active_children()) - before:
        p.join(grace)
    return set(multiprocessing.active_children()) == before


@pytest.mark.slow
def test_a_training_run_leaves_no_stream_worker_alive(mix32, tmp_path):
    """Persistent workers belong to the run: stopped when it ends at max_steps (mid-epoch, the loader still
    holding its workers) and when a damaged shard fails it."""
    before = set(multiprocessing.active_children())
    _train(mix32, tmp_path / "run", max_steps=1)
    assert _only(before)

    bad = shutil.copytree(mix32, tmp_path / "bad")
    os.truncate(bad / "triplets.zarr" / "rgb" / "c" / "1" / "0" / "0" / "0" / "0", 100)
    with pytest.raises(InputError, match="cannot be read"):
        _train(bad, tmp_path / "bad_run")
    assert _only(before)


def _in_process_batches(path, epoch: int, **kw) -> list[dict]:
    """The batches a DataLoader without workers collates from the stream's own samples."""
    import torch

    ref = TripletStream(path, **kw)
    ref.set_epoch(epoch)
    return list(torch.utils.data.DataLoader(ref, batch_size=kw["batch_size"]))


@pytest.mark.slow
def test_pooled_batches_are_the_collated_samples_in_reused_buffers(mix):
    """loader()'s batches come from the pool (pipeline/stream/pool.py): the same tensors as the DataLoader's own
    collation of the stream's samples (augmented in place, channels first), in buffers used again and again."""
    import torch

    path, frames, _ = mix
    kw = dict(seed=4, augment=True, batch_size=2, rank=1, world_size=2)  # 6 batches an epoch, the last of 1
    ds = TripletStream(path, **kw)
    loader = ds.loader(num_workers=2)
    try:
        pointers, batches = set(), 0
        for epoch in range(2):
            ds.set_epoch(epoch)
            want = _in_process_batches(path, epoch, **kw)
            got = 0
            for batch, expect in zip(loader, want):
                assert batch.keys() == expect.keys()
                for k in expect:
                    assert batch[k].dtype == expect[k].dtype and torch.equal(batch[k], expect[k]), (epoch, k)
                pointers.add(batch["frames"].data_ptr())
                got += 1
            assert got == len(want) == len(loader)
            batches += got
        assert loader.dataset.pool.fallbacks == 0
        assert len(pointers) <= 2 * len(loader.dataset.pool.buffers[0]) < batches
    finally:
        ds.close()


@pytest.mark.slow
def test_a_held_batch_is_never_overwritten(mix):
    """A batch the trainer keeps (itself, a view of it, or a tensor detached from it) is not reused for later
    batches while anything references it; the pool then collates into fresh memory, and frees the buffer once
    the last reference is gone."""
    import torch

    path, frames, _ = mix
    ds = TripletStream(path, seed=5, augment=True, batch_size=2)
    loader = ds.loader(num_workers=2)
    pool = loader.dataset.pool
    try:
        it = iter(loader)
        held = next(it)
        view = next(it)["frames"][1:]
        detached = next(it)["frames"].detach()
        copies = [held["frames"].clone(), view.clone(), detached.clone()]
        rest = [b["frames"].clone() for b in it]  # the rest of the epoch: every buffer not held is reused
        for epoch in (1, 2):  # and two more epochs, each batch dropped as the next comes
            ds.set_epoch(epoch)
            for b in loader:
                pass
        assert torch.equal(held["frames"], copies[0]) and torch.equal(view, copies[1])
        assert torch.equal(detached, copies[2])
        assert len(rest) > 3 and not any(torch.equal(r, copies[0]) for r in rest)
        del held, view, detached, b
        ds.set_epoch(3)
        before = pool.fallbacks
        for b in loader:
            pass
        assert pool.fallbacks == before  # the three buffers came back
    finally:
        ds.close()


FORKED_SERVER = """
import json, os, signal, sys, threading
import multiprocessing.forkserver as forkserver

def report(queue):
    handler = signal.getsignal(signal.SIGTERM)
    queue.put({"ppid": os.getppid(), "sigterm_default": handler == signal.SIG_DFL})

if __name__ == "__main__":
    signal.signal(signal.SIGTERM, lambda *a: None)  # a trainer's own handler, which no worker may run
    if sys.argv[1] == "thread":
        threading.Thread(target=threading.Event().wait, daemon=True).start()
    from simvodis_data.pipeline.stream import workers
    ctx = workers.worker_context(fork_here=True)
    server = forkserver._forkserver._forkserver_pid
    queue = ctx.SimpleQueue()
    p = ctx.Process(target=report, args=(queue,))
    p.start()
    got = queue.get()
    p.join()
    cmdline = open(f"/proc/{server}/cmdline", "rb").read().split(b"\\0")
    print(json.dumps({"server": server, "server_cmdline": [c.decode() for c in cmdline if c], **got}))
"""


@pytest.mark.slow  # a fresh interpreter importing torch
@pytest.mark.parametrize("case", ["alone", "thread"])
def test_the_workers_server_is_a_fork_of_the_trainer_only_when_safe(case, tmp_path):
    """worker_context(fork_here=True): the server is a fork of the calling process (so torch's memory is shared,
    not imported again), its workers are its children and never run the trainer's Python signal handlers;
    with another thread running it is a fresh interpreter instead."""
    import json
    import subprocess
    import sys

    script = tmp_path / "server.py"
    script.write_text(FORKED_SERVER)
    out = subprocess.run([sys.executable, str(script), case], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["ppid"] == got["server"] and got["sigterm_default"]
    forked = got["server_cmdline"] == [sys.executable, str(script), case]
    assert forked == (case == "alone"), got["server_cmdline"]


def _message(pool, value: int) -> tuple[dict, object]:
    """A worker's message for a batch of 2 whose frames are all `value`, and the buffer it filled."""
    import numpy as np

    slot, buffer = pool.claim(0, int(pool.iteration))
    buffer.fill_(value)
    K = np.repeat(np.eye(3, dtype=np.float32)[None], 2, 0)
    return {"worker": 0, "slot": slot, "n": 2, "frames": None, "K": K, "inv_K": K.copy(),
            "index": np.arange(2), "pad": np.zeros(2, bool)}, buffer


def test_a_pinned_batch_is_a_copy_and_its_buffer_free_at_once(monkeypatch):
    """Under pin_memory the trainer gets a pinned copy, so CUDA's non-blocking copies read memory no worker
    reuses; the buffer is free at once. Unpinned, the buffer stays the trainer's until nothing uses it."""
    import torch

    from simvodis_data.pipeline.stream import pool as batch_pool

    # no accelerator on this machine, so pin_memory() cannot run: a copy into new memory stands for it
    monkeypatch.setattr(torch.Tensor, "pin_memory", lambda self, *a, **k: self.clone())
    pool = batch_pool.BatchPool(1, 2, 2, (8, 4))
    message, buffer = _message(pool, 7)
    pinned = pool.batch(message, pin=True)
    assert int(pool.state[0, message["slot"]]) == batch_pool.FREE
    buffer.fill_(0)  # a worker refills the freed buffer
    assert bool((pinned["frames"] == 7).all())

    message, buffer = _message(pool, 5)
    held = pool.batch(message, pin=False)
    assert held["frames"].untyped_storage().data_ptr() == buffer.untyped_storage().data_ptr()  # a view, no copy
    view = held["frames"][0]
    del held
    pool.release()
    assert int(pool.state[0, message["slot"]]) == batch_pool.HANDED  # a view of it is still alive
    del view
    pool.release()
    assert int(pool.state[0, message["slot"]]) == batch_pool.FREE


KILLED_PARENT = """
import sys, time
from simvodis_data.pipeline.stream import workers

if __name__ == "__main__":
    if sys.argv[2] == "forked":
        workers.worker_context(fork_here=True)  # as `simvodis-data train` starts its workers' server
    from simvodis_data.pipeline.stream.loader import TripletStream
    stream = TripletStream(sys.argv[1], shuffle=True, batch_size=2)
    batches = iter(stream.loader(num_workers=2))
    next(batches)
    print("ready", flush=True)
    time.sleep(600)
"""


@pytest.mark.slow  # a fresh interpreter importing torch, then the workers' server and two workers
@pytest.mark.parametrize("server", ["forked", "fresh"])
def test_a_kill_9_of_the_parent_leaves_no_worker_server_or_semaphore(mix, server, tmp_path):
    import signal
    import subprocess
    import sys

    script = tmp_path / "parent.py"
    script.write_text(KILLED_PARENT)
    parent = subprocess.Popen([sys.executable, str(script), str(mix[0]), server], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout.readline().strip() == "ready"
        family = processes.descendants(parent.pid)
        semaphores = processes.shared_memory(family | {parent.pid})
        assert len(family) >= 3 and semaphores, (family, semaphores)  # the server, two workers (and the tracker)
    finally:
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
    left, shm = processes.outlived(family, semaphores, within=20)
    assert not left, "children outlived the killed parent"
    assert not shm, "semaphores left in /dev/shm"
