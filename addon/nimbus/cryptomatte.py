"""Cryptomatte for volumes, under Cycles' pass names (CryptoObject00.., CryptoMaterial00..), so
the compositor's Cryptomatte node picks mattes from a Nimbus render as from a Cycles one.

The core keeps, per pixel, the share of camera samples whose first real collision lies in each
volume description (settings.cryptomatte; weighted by the path weight, so a thin haze covers
a pixel in proportion to its opacity). Here those are named by object and material, hashed as
the Cryptomatte specification asks (MurmurHash3_32 of the name, the hash's bits read as a
float32 with the exponent kept off 0 and 255), sorted per pixel and written two ranks per RGBA
layer, with the manifest in the render result's metadata."""
import json
import struct

import numpy as np

DEFAULT_DEPTH = 6  # View Layer > Passes > Cryptomatte > Levels (Cycles' default)


def murmur3_32(data, seed=0):
    """MurmurHash3, x86 32-bit (the Cryptomatte specification's hash of a name)."""
    c1, c2, h = 0xCC9E2D51, 0x1B873593, seed
    n = len(data) // 4 * 4
    for i in range(0, n, 4):
        k = int.from_bytes(data[i:i + 4], "little")
        k = (k * c1) & 0xFFFFFFFF
        k = ((k << 15) | (k >> 17)) & 0xFFFFFFFF
        k = (k * c2) & 0xFFFFFFFF
        h ^= k
        h = ((h << 13) | (h >> 19)) & 0xFFFFFFFF
        h = (h * 5 + 0xE6546B64) & 0xFFFFFFFF
    k = 0
    tail = data[n:]
    for i in reversed(range(len(tail))):
        k = (k << 8) | tail[i]
    if tail:
        k = (k * c1) & 0xFFFFFFFF
        k = ((k << 15) | (k >> 17)) & 0xFFFFFFFF
        k = (k * c2) & 0xFFFFFFFF
        h ^= k
    h ^= len(data)
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & 0xFFFFFFFF
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & 0xFFFFFFFF
    h ^= h >> 16
    return h


def name_hash(name):
    """(the id as a float32, its hex for the manifest) of a name."""
    h = murmur3_32(name.encode("utf-8"))
    exponent = (h >> 23) & 0xFF
    if exponent in (0, 0xFF):  # no denormals, infinities or NaNs
        h ^= 1 << 23
    return struct.unpack("<f", struct.pack("<I", h))[0], f"{h:08x}"


def layer_key(layer_name):
    """The metadata key of a Cryptomatte layer: the first 7 hex digits of its name's hash."""
    return f"{murmur3_32(layer_name.encode('utf-8')):08x}"[:7]


def wanted(view_layer):
    """{'Object': bool, 'Material': bool} of the view layer's Cryptomatte passes."""
    return {"Object": bool(getattr(view_layer, "use_pass_cryptomatte_object", False)),
            "Material": bool(getattr(view_layer, "use_pass_cryptomatte_material", False))}


def pass_names(kind, depth):
    """Cycles' names of one kind's layers: two ranks per RGBA layer."""
    return [f"Crypto{kind}{i:02d}" for i in range((max(1, depth) + 1) // 2)]


class Mattes:
    """The names behind the core's volume description indices, and the passes to write."""

    def __init__(self, desc, view_layer, material_of):
        self.kinds = [k for k, on in wanted(view_layer).items() if on]
        self.depth = int(getattr(view_layer, "pass_cryptomatte_depth", DEFAULT_DEPTH))
        self.layer = view_layer.name
        names = {"Object": [v.get("name", f"volume {i}") for i, v in enumerate(desc["volumes"])]}
        names["Material"] = [material_of(n) for n in names["Object"]]
        # Per kind: index -> (float id, hex), and the manifest {name: hex}.
        self.ids, self.manifests = {}, {}
        for kind in self.kinds:
            hashed = [name_hash(n) for n in names[kind]]
            self.ids[kind] = np.array([h[0] for h in hashed] + [0.0], np.float32)  # [-1]: no object
            self.manifests[kind] = {n: h[1] for n, h in zip(names[kind], hashed)}

    def passes(self):
        return [name for kind in self.kinds for name in pass_names(kind, self.depth)]

    def metadata(self):
        """(field, value) pairs for the render result's stamp data, as Cycles writes them."""
        out = []
        for kind in self.kinds:
            name = f"{self.layer}.Crypto{kind}"
            key = f"cryptomatte/{layer_key(name)}"
            out += [(f"{key}/name", name), (f"{key}/hash", "MurmurHash3_32"),
                    (f"{key}/conversion", "uint32_to_float32"),
                    (f"{key}/manifest", json.dumps(self.manifests[kind], sort_keys=True))]
        return out

    def images(self, pairs):
        """{pass name: H x W x 4} from the core's H x W x K x 2 (index, coverage) pairs."""
        idx = pairs[..., 0].astype(np.int64)
        cov = pairs[..., 1].astype(np.float32)
        out = {}
        for kind in self.kinds:
            ids = self.ids[kind][idx]  # (index -1 reads the trailing 0)
            out.update(zip(pass_names(kind, self.depth), ranked_layers(ids, cov, self.depth)))
        return out


def ranked_layers(ids, cov, depth):
    """RGBA layers (two ranks each, Levels `depth`) from per-pixel ids and coverages in any
    order: equal ids summed (objects sharing a material, instances of one object, a farm's
    ranges), then ranked largest first."""
    ids, cov = merge_equal(ids, cov)
    order = np.argsort(-cov, axis=-1, kind="stable")
    ids, cov = np.take_along_axis(ids, order, -1), np.take_along_axis(cov, order, -1)
    out = []
    for layer in range((max(1, depth) + 1) // 2):
        img = np.zeros(ids.shape[:2] + (4,), np.float32)
        for r in range(2):
            rank = 2 * layer + r
            if rank < ids.shape[-1] and rank < depth:
                img[..., 2 * r] = ids[..., rank]
                img[..., 2 * r + 1] = cov[..., rank]
        out.append(img)
    return out


def merge_equal(ids, cov):
    """Per pixel, the coverage of slots with the same id summed into the first of them."""
    ids, cov = ids.copy(), cov.copy()
    k = ids.shape[-1]
    for i in range(k):
        for j in range(i + 1, k):
            same = (ids[..., j] == ids[..., i]) & (cov[..., i] > 0) & (cov[..., j] > 0)
            cov[..., i] += np.where(same, cov[..., j], 0.0)
            cov[..., j] = np.where(same, 0.0, cov[..., j])
    return ids, cov
