"""The QA page of a mix folder: the share of each source as planned and as realised, the leakage guard's result,
the shard sizes, and sample triplets as the stream yields them, augmented (and flipped, with K)."""
from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
from tqdm import tqdm

from ..storage import location
from ...core import pictures
from . import html_kit

SAMPLES = 4  # triplets of a mix shown as the stream yields them


def mix_page(url: str, fs, root: str, storage_options: dict, progress: bool) -> tuple[str, str]:
    from ..storage.mix_folder import read_mix_json

    info = read_mix_json(url, storage_options)
    manifest = pq.read_table(fs.open(location.join(root, "manifest.parquet"), "rb"),
                             columns=["dataset", "sequence", "environment"]).to_pandas()
    M = max(int(info["triplets"]), 1)
    W, H = info["size"]
    facts = [("recipe", f"{info['recipe'].get('kind')} {info['recipe'].get('name')}: "
                        f"{info['recipe'].get('description') or ''}"), ("split", info["split"]), ("seed", info["seed"]),
             ("triplets", info["triplets"]), ("size", f"{W}x{H}"), ("codec", info.get("codec")),
             ("shards", f"{info['shards']} of {info['shard_triplets']} triplets")]
    steps = tqdm(total=3, desc="qa page", unit="part", disable=not progress, dynamic_ncols=True)
    parts = [f"<h2>Mix</h2>{html_kit.facts(facts)}", _shares(info, manifest, M)]
    steps.update()
    parts.append(_guard(info))
    parts.append(_shard_sizes(fs, root))
    steps.update()
    parts.append(_stream_samples(url, info, storage_options))
    steps.update()
    steps.close()
    return f"{info['recipe'].get('name')}: mix QA", "\n".join(parts)


def _shares(info: dict, manifest, M: int) -> str:
    realised = manifest["dataset"].value_counts()
    rows = []
    for s in info["recipe"].get("sources", []):
        weight, value = s.get("weight"), s.get("value")
        planned = (f"{value:.1%} of the mix" if weight == "proportion" else f"{int(value)} triplets" if weight == "choose"
                   else f"every triplet x{value:g}")
        n = int(realised.get(s["dataset"], 0))
        rows.append({"dataset": s["dataset"], "sequences": ", ".join(s.get("sequences") or []) or "all",
                     "weight": f"{weight} = {value:g}", "planned": planned, "realised (dataset)": f"{n} ({n / M:.1%})"})
    env = ", ".join(f"{k} {v} ({v / M:.1%})" for k, v in manifest["environment"].value_counts().items())
    return f"<h3>Share of each source</h3>{html_kit.table(rows)}<p>environments: {html_kit.escape(env)}</p>"


def _guard(info: dict) -> str:
    dropped = info.get("dropped_test_scenes") or []
    rule = "left out" if info["recipe"].get("drop_test_scenes") else "refused (drop_test_scenes = false)"
    text = (f"passed: no triplet of a test scene is in the mix; test scenes are {rule}; "
            f"{len(dropped)} were left out")
    return f"<h3>Leakage guard</h3><p>{html_kit.escape(text)}</p>" + (html_kit.table([{"left out": d} for d in dropped[:50]]) if dropped else "")


def _shard_sizes(fs, root: str) -> str:
    found = fs.find(location.join(root, "triplets.zarr", "rgb"), detail=True)
    sizes = np.array([d["size"] for p, d in found.items() if not p.endswith("zarr.json")], float) / 2 ** 20
    if not len(sizes):
        return "<h3>Shard sizes</h3><p>no shard files</p>"
    return (f"<h3>Shard sizes</h3><p>{len(sizes)} shard files: min {sizes.min():.2f}, median {np.median(sizes):.2f}, "
            f"max {sizes.max():.2f} MiB</p>" + html_kit.svg_histogram(*np.histogram(sizes, 20), "shard file (MiB)", "files"))


def _stream_samples(url: str, info: dict, storage_options: dict) -> str:
    from ..stream import augment as augmentation
    from ..stream.loader import TripletStream

    seed = int(info["seed"])
    stream = TripletStream(url, shuffle=True, seed=seed, augment=True, storage_options=storage_options)
    stored = TripletStream(url, shuffle=True, seed=seed, augment=False, storage_options=storage_options)
    cells = []
    for (sample, plain), _ in zip(zip(stream, stored), range(SAMPLES)):
        row = int(sample["index"])
        flip = augmentation.draw(seed, 0, row).flip
        K = sample["K"].numpy()
        strip = lambda s: np.concatenate([s["frames"][i].permute(1, 2, 0).numpy()[..., ::-1] for i in range(3)], 1)
        both = np.concatenate([pictures.titled(np.ascontiguousarray(strip(plain)), "as stored (t-k, t, t+k)"),
                               pictures.titled(np.ascontiguousarray(strip(sample)),
                                               f"as streamed: augmented{', flipped' if flip else ''}")], 0)
        label = f"row {row}: K fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} cx {K[0, 2]:.1f} cy {K[1, 2]:.1f}"
        caption = f"{label}; top: as stored, bottom: as streamed: augmented{', flipped' if flip else ''}"
        cells.append(f"<figure>{html_kit.image(pictures.titled(both, label, (60, 60, 60)), label)}"
                     f"<figcaption>{html_kit.escape(caption)}</figcaption></figure>")
    return ("<h3>Sample triplets as the stream yields them</h3><p>epoch 0 of TripletStream(shuffle=True, "
            f"augment=True, seed={seed}); a flip mirrors K (cx' = W - 1 - cx)</p>" + "".join(cells))
