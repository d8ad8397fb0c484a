#!/usr/bin/env python3
"""The README's Performance table from the JSON of one or more `scripts/bench-sitting` folders:
each cell the median over the rounds, each ratio the median of the per-round ratios (ours and the
peer's of the same round), with their range. Standard library only."""
import glob
import json
import statistics as st
import sys


def load(dirs, pattern):
    return [json.load(open(f)) for d in dirs for f in sorted(glob.glob(f"{d}/{pattern}"))]


def fps(render, shadows, msaa, cameras):
    return next(r["fps"] for r in render["rows"] if (r["shadows"], r["msaa"], r["cameras"]) == (shadows, msaa, cameras))


def ratio(ours, peer):
    rs = [a / b for a, b in zip(ours, peer)]
    return f"{st.median(rs):.2f}× ({min(rs):.2f}–{max(rs):.2f}, {len(rs)} rounds)"


def main(dirs):
    if not dirs:
        sys.exit("usage: bench_summary.py SITTING_DIR [SITTING_DIR ...]")
    physics = load(dirs, "physics_*.json")
    render = load(dirs, "render_*.json")
    mujoco = [m["summary"] for m in load(dirs, "mujoco_*.json")]
    if not (physics and render and mujoco) or not (len(physics) == len(render) == len(mujoco)):
        sys.exit(f"{dirs}: physics, render and mujoco files missing or of unequal rounds")
    med = lambda m, k: m[k]["median"]
    rows = []
    ours = [p["physics_steps_per_s_2ms_equiv"] for p in physics]
    peer = [med(m, "physics_steps_per_s") for m in mujoco]
    rows.append(("physics, steps/s in 2 ms equivalents", f"{st.median(peer):,.0f}", f"{st.median(ours):,.0f}", ratio(ours, peer)))
    for name, key, sh, ms in [
        ("render fps, shadows + 4× MSAA", "render_fps_shadow_msaa4", True, 4),
        ("render fps, 4× MSAA", "render_fps_noshadow_msaa4", False, 4),
        ("render fps, neither", "render_fps_noshadow_nomsaa", False, 1),
    ]:
        ours = [fps(r, sh, ms, 1) for r in render]
        peer = [med(m, key) for m in mujoco]
        rows.append((name, f"{st.median(peer):.1f}", f"{st.median(ours):.1f}", ratio(ours, peer)))
    evals = load(dirs, "eval.json")
    if evals:
        rt = [e["realtime_factor"] for e in evals]
        peer_rt = [10.0 / med(m, "pick_place_wall_s_per_10s_sim_shadow_msaa4") for m in mujoco]
        rows.append(("closed loop, × real time", f"{st.median(peer_rt):.2f}", f"{st.median(rt):.2f}", f"{st.median(rt) / st.median(peer_rt):.1f}× (medians)"))
    gens = load(dirs, "generate.json")
    if gens:
        rows.append(("generate, paired episodes/min", "–", f"{st.median([g['episodes_per_min'] for g in gens]):.1f}", "–"))
    torch, train = load(dirs, "torch_*.json"), load(dirs, "train_*.json")
    for w, k, name in [
        ("unet", "fwd_ms", "unet forward, ms"),
        ("unet", "step_ms", "unet training step, ms"),
        ("transformer", "fwd_ms", "transformer forward, ms"),
        ("transformer", "step_ms", "transformer training step, ms"),
        ("unet_infer", "fwd_ms", "unet inference (batch 1), ms"),
    ]:
        if torch and train:
            ours = [t[w][k] for t in train]
            peer = [t[w][k] for t in torch]
            rows.append((name, f"{st.median(peer):.1f}", f"{st.median(ours):.1f}", ratio(ours, peer)))
    print("| figure | peer | h2r | ratio h2r / peer |")
    print("|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
