#!/usr/bin/env python3
"""Loads an `h2r generate` dataset with the `lerobot` package itself and checks what it returns.

    python scripts/check_lerobot.py DATASET_DIR [--video-backend pyav]

Needs `pip install lerobot` (it brings torch); not part of the test suite, which checks the layout
with its own reader. Prints one line per check and exits non-zero on the first failure.
"""
import argparse
import json
import sys
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("root", type=Path)
    ap.add_argument("--video-backend", default="pyav")
    args = ap.parse_args()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    info = json.loads((args.root / "meta/info.json").read_text())
    meta = LeRobotDatasetMetadata("h2r/local", root=args.root)
    print(f"lerobot metadata: {meta.total_episodes} episodes, {meta.total_frames} frames, fps {meta.fps}, "
          f"tasks {list(meta.tasks.index)}")
    assert meta.total_episodes == info["total_episodes"] and meta.total_frames == info["total_frames"]
    ds = LeRobotDataset("h2r/local", root=args.root, video_backend=args.video_backend)
    print(f"lerobot dataset: len {len(ds)}, features {sorted(ds.features)}")
    assert len(ds) == info["total_frames"]
    h, w = info["features"]["observation.images.human"]["shape"][:2]
    # First and last frame of every episode, and one in the middle.
    for e in range(meta.total_episodes):
        ep = meta.episodes[e]
        lo, hi = ep["dataset_from_index"], ep["dataset_to_index"]
        for i in (lo, (lo + hi) // 2, hi - 1):
            item = ds[i]
            assert int(item["episode_index"]) == e, (i, item["episode_index"], e)
            assert int(item["index"]) == i
            for k in ("observation.images.human", "observation.images.robot"):
                img = item[k]
                assert tuple(img.shape) == (3, h, w), (k, tuple(img.shape))
                assert 0.0 <= float(img.min()) and float(img.max()) <= 1.0
                assert float(img.std()) > 0.01, f"{k} of frame {i} is flat"
            assert tuple(item["observation.state"].shape) == (8,)
            assert tuple(item["action"].shape) == (8,)
            assert tuple(item["observation.hand.keypoints"].shape) == (63,)
            assert item["task"] == meta.tasks.index[int(item["task_index"])]
        print(f"episode {e}: frames {lo}..{hi} load (images {h}x{w}, state, action, hand), task {item['task']!r}")
    print("lerobot: ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
