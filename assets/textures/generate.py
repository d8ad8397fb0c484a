#!/usr/bin/env python3
"""Writes the image-file textures of assets/materials.toml (cork.png, marble.png), deterministically,
with only the standard library: `python3 assets/textures/generate.py`."""
import math, random, struct, zlib, pathlib

N = 256
here = pathlib.Path(__file__).parent


def png(path, rows):
    raw = b"".join(b"\x00" + bytes(r) for r in rows)
    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
    data = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", N, N, 8, 2, 0, 0, 0))
    data += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    path.write_bytes(data)


def lattice(rng, p):
    return [[rng.random() for _ in range(p)] for _ in range(p)]


def value(g, p, u, v):
    x, y = u * p, v * p
    x0, y0 = int(math.floor(x)), int(math.floor(y))
    fx, fy = x - x0, y - y0
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    a, b = g[y0 % p][x0 % p], g[y0 % p][(x0 + 1) % p]
    c, d = g[(y0 + 1) % p][x0 % p], g[(y0 + 1) % p][(x0 + 1) % p]
    return (a + (b - a) * sx) * (1 - sy) + (c + (d - c) * sx) * sy


def fbm(grids, u, v):
    s = n = 0.0
    amp = 1.0
    for p, g in grids:
        s += amp * value(g, p, u, v)
        n += amp
        amp *= 0.5
    return s / n


def cork():
    rng = random.Random(7)
    grids = [(p, lattice(rng, p)) for p in (16, 32, 64, 128)]
    rows = []
    for y in range(N):
        row = []
        for x in range(N):
            t = fbm(grids, x / N, y / N)
            speck = 1.0 if rng.random() < 0.04 else 0.0
            k = 0.55 + 0.6 * (t - 0.5) - 0.25 * speck
            row += [int(min(255, max(0, c * k))) for c in (196, 150, 104)]
        rows.append(row)
    png(here / "cork.png", rows)


def marble():
    rng = random.Random(11)
    grids = [(p, lattice(rng, p)) for p in (4, 8, 16, 32)]
    rows = []
    for y in range(N):
        row = []
        for x in range(N):
            u, v = x / N, y / N
            t = math.sin(2 * math.pi * (2 * u + 3.0 * fbm(grids, u, v)))
            vein = (1 - abs(t)) ** 6
            k = 0.92 - 0.45 * vein
            row += [int(min(255, max(0, c * k))) for c in (236, 234, 230)]
        rows.append(row)
    png(here / "marble.png", rows)


if __name__ == "__main__":
    cork()
    marble()
