"""Load a LeRobotDataset with lerobot-dataset's own LeRobotDataset and report what it sees, as JSON.

Runs in the venv scripts/install_lerobot_loader.sh makes (.venv-lerobot), not in
manyhands' own: ``.venv-lerobot/bin/python scripts/lerobot_load_check.py DATASET_DIR``.
Prints one JSON object: episodes, frames, fps, per feature the shape of one frame's
value, the task of the first and last frame, and per video feature the shape, dtype
and value range of the frames it decoded (first, middle and last frame of every
episode) with each frame's mean value, to compare with another decoder. Exit 1 with the reason on stderr if loading or decoding fails.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    """Load the dataset at argv[0] and print what LeRobot reads from it."""
    if len(argv) != 1:
        print("usage: lerobot_load_check.py DATASET_DIR", file=sys.stderr)
        return 2
    root = Path(argv[0]).resolve()
    from ledataset.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("manyhands/check", root=root)
    report = {"episodes": dataset.num_episodes, "frames": dataset.num_frames, "fps": dataset.fps,
              "features": {}, "videos": {}, "tasks": [], "episode_lengths": []}
    first = dataset[0]
    for key, value in first.items():
        report["features"][key] = list(getattr(value, "shape", ())) if not isinstance(value, str) else "str"
    picks = []
    for episode in range(dataset.num_episodes):
        start = int(dataset.meta.episodes[episode]["dataset_from_index"])
        end = int(dataset.meta.episodes[episode]["dataset_to_index"])
        report["episode_lengths"].append(end - start)
        picks += [start, (start + end) // 2, end - 1]
    report["picks"] = picks
    report["frame_means"] = {key: [] for key in dataset.meta.video_keys}
    for index in picks:
        item = dataset[index]
        report["tasks"].append(item["task"])
        for key in dataset.meta.video_keys:
            frame = item[key]
            seen = report["videos"].setdefault(key, {"shape": list(frame.shape), "dtype": str(frame.dtype),
                                                     "min": 1.0, "max": 0.0, "decoded": 0})
            seen["min"] = min(seen["min"], float(frame.min()))
            seen["max"] = max(seen["max"], float(frame.max()))
            seen["decoded"] += 1
            report["frame_means"][key].append(float(frame.mean()))
    report["stats_keys"] = sorted(dataset.meta.stats) if dataset.meta.stats else []
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
