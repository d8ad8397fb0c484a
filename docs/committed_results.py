#!/usr/bin/env python3
"""Whether a committed results file still describes a committed checkpoint.

Usage: committed_results.py RESULTS_JSON CHECKPOINT_DIR|- SUITE|@RUN_DIR

Exits 0 when RESULTS_JSON (a copy of a finished run's results.json kept under docs/) was scored on
the committed episode set SUITE as it is now (its hash) and with the checkpoint as it is now: every
`fnv1a:` hash of its `policy_checkpoint` identity matches, in order, the checkpoint's weights, the
video model's hash its meta.json records (where it names one) and its KNN index (where the
identity has one); `-` for a policy without a checkpoint (the references). Exits 1, saying why on
stderr, otherwise. The physics and the renderer are not part of the check: a change to either
alters episodes, and the runs must then be scored again (delete the copies under docs/). The table
scripts use it to reuse a scored run instead of scoring it again on a machine that has lost its
runs/ folder.

A sampled episode set (another seed, or a few episodes of each row) is not committed: `@RUN_DIR`
names a finished run scored on it by this machine's binary (the privileged reference's, which
takes seconds), and the set's hash is read from its results.json instead.
"""
import json
import sys
from pathlib import Path


def fnv1a(data: bytes) -> str:
    h = 0xCBF29CE484222325
    for b in data:
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"{h:016x}"


def episode_set_hash(suite: str) -> str | None:
    # eval hashes the specs as serde writes them, one per line: the committed file's bytes, which
    # serde wrote. A file rewritten in another layout fails the check, which is the safe side.
    path = Path(f"assets/episodes/{suite}.jsonl")
    return fnv1a(path.read_bytes()) if path.is_file() else None


def main() -> int:
    if len(sys.argv) != 4:
        print(__doc__, file=sys.stderr)
        return 2
    results, ck, suite = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
    if not results.is_file():
        return 1
    r = json.loads(results.read_text())
    want_set = r.get("episode_set", {}).get("hash")
    if suite.startswith("@"):
        witness = Path(suite[1:]) / "results.json"
        if not witness.is_file():
            print(f"{results}: no {witness} to read the sampled episode set from; scoring it", file=sys.stderr)
            return 1
        have_set = json.loads(witness.read_text()).get("episode_set", {}).get("hash")
    else:
        have_set = episode_set_hash(suite)
    if have_set is None:
        print(f"{results}: `{suite}` is not a committed episode set; scoring it", file=sys.stderr)
        return 1
    if want_set != have_set:
        print(f"{results}: scored on another `{suite}` episode set ({want_set}, now {have_set})", file=sys.stderr)
        return 1
    identity = r.get("policy_checkpoint") or ""
    if str(ck) == "-":
        if identity:
            print(f"{results}: scored with the checkpoint `{identity}`, none given", file=sys.stderr)
            return 1
        return 0
    hashes = [w.split(":", 1)[1] for w in identity.split() if w.startswith("fnv1a:")]
    # The identity the policy would report now: its weights' hash, the video model's hash as its
    # meta.json records it (the policy refuses a video model that does not match it), its index's.
    now = [fnv1a((ck / "model.safetensors").read_bytes())]
    meta = json.loads((ck / "meta.json").read_text())
    if isinstance(meta.get("vpm"), dict) and "hash" in meta["vpm"]:
        now.append(meta["vpm"]["hash"])
    if " index fnv1a:" in identity:
        now.append(fnv1a((ck / "index.json").read_bytes()))
    if hashes != now:
        print(f"{results}: scored as `{identity}`, {ck} is now {now}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
