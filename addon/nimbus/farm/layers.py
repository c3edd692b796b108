"""Multilayer EXRs of sample ranges, and their exact merge.

A range's EXR (written by `nimbus.cli render --multilayer`) holds every pass as the mean of
that range's finite samples per pixel, and the Sample Count pass holds how many there were.
Merging weights each range by its per-pixel count, in double precision, so the merge of
ranges [0, a) and [a, n) is the render of [0, n) up to float rounding. Cryptomatte's layers
merge by id: each range's coverages weighted the same way, summed per object, ranked again
(exact while a pixel holds no more objects than the layers have ranks). Every pass needs a
rule here: a pass without one is refused, never merged by guess."""
import re
from pathlib import Path

import numpy as np

# Pass name -> how ranges combine: "mean" (weighted by Sample Count) or "sum" (counts).
MERGE_RULES = {
    "Combined": "mean",
    "VolumeDir": "mean",
    "VolumeInd": "mean",
    "Emit": "mean",
    "Denoising Albedo": "mean",
    "Denoising Normal": "mean",
    "Lookups": "sum",       # density lookups per pixel: the range's total
    "Sample Count": "sum",  # finite samples per pixel
}
COUNT_PASS = "Sample Count"
# Cryptomatte's layers (CryptoObject00, ...): per kind, every range's (id, coverage) ranks are
# weighted by its Sample Count, summed per id and ranked again (crypto_merge).
CRYPTO = re.compile(r"^Crypto(Object|Material|Asset)(\d\d)$")


class LayerError(ValueError):
    """An EXR that cannot be merged (a message for the user)."""


def read_layers(path):
    """{pass name: (array H x W x C float32, channel names)} of a Blender multilayer EXR, and
    the header of its first part (the frame's metadata)."""
    import OpenEXR

    path = Path(path)
    try:
        f = OpenEXR.File(str(path))
    except Exception as e:
        raise LayerError(f"{path}: not a readable EXR ({e})") from None
    passes, header = {}, None
    with f:
        for part in f.parts:
            name = part.name()
            header = header if header is not None else dict(part.header)
            # Blender names parts "<view layer>.<pass>"; channels "<part>.<X>" or grouped "RGB(A)".
            pass_name = name.split(".", 1)[1] if "." in name else name
            # One group (RGB, RGBA: OpenEXR's module joins those) or single channels (X, Y, Z...).
            if len(part.channels) == 1:
                (key, ch), = part.channels.items()
                px = np.asarray(ch.pixels, np.float32)
                passes[pass_name] = (px[..., None] if px.ndim == 2 else px,
                                     key[len(name) + 1:] if key.startswith(name + ".") else key)
            else:
                keys = sorted(part.channels, key=lambda k: "XYZWUV".find(k[-1]) if k[-1] in "XYZWUV" else ord(k[-1]))
                px = np.stack([np.asarray(part.channels[k].pixels, np.float32) for k in keys], axis=-1)
                passes[pass_name] = (px, tuple(k[len(name) + 1:] if k.startswith(name + ".") else k for k in keys))
    if COUNT_PASS not in passes or "Combined" not in passes:
        raise LayerError(f"{path}: no {'Sample Count' if COUNT_PASS not in passes else 'Combined'} pass "
                         "(ranges must be rendered with --multilayer)")
    return passes, header


def merge_layers(ranges):
    """The merge of several ranges' read_layers() passes (one frame): means weighted by each
    range's Sample Count per pixel, counts summed; all in float64."""
    if not ranges:
        raise LayerError("nothing to merge")
    names = list(ranges[0])
    for r in ranges[1:]:
        if sorted(r) != sorted(names):
            raise LayerError(f"ranges hold different passes: {sorted(names)} and {sorted(r)}")
    for name in names:
        if name not in MERGE_RULES and not CRYPTO.match(name):
            raise LayerError(f"pass '{name}' has no merge rule (known: {', '.join(MERGE_RULES)}, Cryptomatte)")
    shape = ranges[0]["Combined"][0].shape[:2]
    for r in ranges:
        if r["Combined"][0].shape[:2] != shape:
            raise LayerError(f"ranges differ in size: {shape} and {r['Combined'][0].shape[:2]}")
    counts = [r[COUNT_PASS][0][..., 0].astype(np.float64) for r in ranges]
    total = np.sum(counts, axis=0)
    out = {}
    crypto = {}  # kind -> its layer names
    for n in sorted(names):
        m = CRYPTO.match(n)
        if m:
            crypto.setdefault(m.group(1), []).append(n)
    for layer_names in crypto.values():
        out.update(crypto_merge(ranges, layer_names, counts, total))
    for name in names:
        if name in out:
            continue
        chans = ranges[0][name][1]
        if MERGE_RULES[name] == "sum":
            merged = np.sum([r[name][0].astype(np.float64) for r in ranges], axis=0)
        else:
            acc = np.sum([r[name][0].astype(np.float64) * n[..., None] for r, n in zip(ranges, counts)], axis=0)
            plain = np.mean([r[name][0].astype(np.float64) for r in ranges], axis=0)  # (alpha where no sample)
            merged = np.where(total[..., None] > 0, acc / np.maximum(total, 1)[..., None], plain)
        out[name] = (merged.astype(np.float32), chans)
    return out


def crypto_merge(ranges, layer_names, counts, total):
    """One kind's Cryptomatte layers merged: each range's coverages weighted by its samples per
    pixel, summed per id over the ranges, ranked again (largest first) into as many ranks."""
    from ..cryptomatte import ranked_layers
    ids, covs = [], []
    for r, n in zip(ranges, counts):
        w = np.where(total > 0, n / np.maximum(total, 1), 1.0 / len(ranges))
        for name in layer_names:
            img = r[name][0]
            for k in (0, 2):
                ids.append(img[..., k])
                covs.append(img[..., k + 1] * w)
    merged = ranked_layers(np.stack(ids, -1), np.stack(covs, -1).astype(np.float32), 2 * len(layer_names))
    return {name: (img, ranges[0][name][1]) for name, img in zip(layer_names, merged)}


def write_layers(path, passes, header=None, layer="ViewLayer"):
    """A multilayer EXR as Blender writes it: one part per pass, named '<layer>.<pass>'."""
    import OpenEXR

    keep = {k: v for k, v in (header or {}).items()
            if k not in ("channels", "dataWindow", "displayWindow", "name", "type", "chunkCount", "compression",
                         "lineOrder", "colorInteropID")}
    parts = []
    for i, (name, (px, chans)) in enumerate(passes.items()):
        part = f"{layer}.{name}"
        head = dict(keep if i == 0 else {}, compression=OpenEXR.ZIP_COMPRESSION)
        if isinstance(chans, tuple):  # single channels, each of its own name
            channels = {f"{part}.{c}": np.ascontiguousarray(px[..., k], np.float32) for k, c in enumerate(chans)}
        elif px.shape[-1] == 1:
            channels = {f"{part}.{chans}": np.ascontiguousarray(px[..., 0], np.float32)}
        else:
            channels = {part: np.ascontiguousarray(px, np.float32)}
        parts.append(OpenEXR.Part(head, channels, part))
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    with OpenEXR.File(parts) as f:
        f.write(str(tmp))
    tmp.replace(path)  # whole or not at all: a resumed job trusts what it finds
