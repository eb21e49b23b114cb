"""Does the instruction shown still predict the expert's lateral label? Expert episodes against DAgger.

    python scripts/text_label_agreement.py ~/.cache/tokenbench/data/default

For every episode set under DATA (the expert's `long`, `short`, `tiny` and each `dagger-*` round),
on the highway routes only (l01-l10, s12-s16, t12-t16: lanes run along the world x axis, so a lateral
world offset is a lane offset), per instruction kind shown (misleading ones marked): how many samples,
and how often the label's last waypoint (2.5 s ahead), turned back into the world frame with the
recorded pose, lies more than 2 m to the left or to the right of the ego (half a lane).

In the expert's episodes the text and the label agree: under "follow the lane" the label leaves the
lane in a few per cent of the samples, and lane changes go the way the words say. In DAgger episodes
the learner drives and the expert labels the way back to the route lane; under navigator 1 (data
collected before NAVIGATOR_VERSION 2) the navigator moved on with route progress, so a lane change the
learner missed was still to be made under the next instruction ("follow the lane"). Navigator 2 keeps
the lane change until it is done (tokenbench.sim.instructions), which this script measures too.
A diagnostic (docs/model.md, "Why the driving targets are missed (details)"), not part of the pipeline.
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

import numpy as np
from safetensors import safe_open

from tokenbench.sim.dataset import read_manifest

HIGHWAY_ROUTES = (
    {f"l{i:02d}" for i in range(1, 11)}
    | {f"s{i:02d}" for i in range(12, 17)}
    | {f"t{i:02d}" for i in range(12, 17)}
)
SIDE_M = 2.0  # half a 4-m lane


def leftward_offset(waypoint: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Ego-frame points [S, 2] (x forward, y left) -> their leftward world offset [S] (highway-env's
    world is y-down, so left is -y; the inverse of tokenbench.sim.expert.to_ego_frame)."""
    c, s = np.cos(heading), np.sin(heading)
    return waypoint[:, 1] * c - waypoint[:, 0] * s


def kind_stats(files: list[Path]) -> dict[str, list[int]]:
    """kind -> [samples, label > SIDE_M to the left, label > SIDE_M to the right]."""
    stats: dict[str, list[int]] = collections.defaultdict(lambda: [0, 0, 0])
    for path in files:
        with safe_open(str(path), "np") as h:
            meta = json.loads(h.metadata()["meta"])
            if meta["route"] not in HIGHWAY_ROUTES:
                continue
            left = leftward_offset(h.get_tensor("waypoints")[:, -1], h.get_tensor("pose")[:, 2])
            shown = h.get_tensor("instruction_index")
        info = meta.get("instruction_info", [])
        for i in range(len(meta["instructions"])):
            sel = shown == i
            if not sel.any():
                continue
            entry = info[i] if i < len(info) and isinstance(info[i], dict) else {}
            key = entry.get("kind", "?") + (" (misleading)" if entry.get("misleading") else "")
            s = stats[key]
            s[0] += int(sel.sum())
            s[1] += int((left[sel] > SIDE_M).sum())
            s[2] += int((left[sel] < -SIDE_M).sum())
    return stats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="a data directory (tokenbench's <home>/data/<profile>)")
    ap.add_argument("--top", type=int, default=6, help="kinds shown per source, most samples first")
    args = ap.parse_args()
    sources = [args.data / t for t in ("long", "short", "tiny")] + sorted(args.data.glob("dagger-*"))
    shown_any = False
    for src in sources:
        # the episodes each manifest lists (a DAgger round keeps one data directory per track)
        manifests = [m.parent for m in sorted(src.glob("**/manifest.json"))]
        stats = kind_stats([p for root in manifests for p in read_manifest(root).paths()])
        if not stats:
            continue
        shown_any = True
        print(f"== {src.name} (highway routes)")
        for kind, (n, left, right) in sorted(stats.items(), key=lambda kv: -kv[1][0])[: args.top]:
            print(f"   {kind:28s} n={n:6d}  label > {SIDE_M:.0f} m left {100 * left / n:5.1f} %"
                  f"  right {100 * right / n:5.1f} %")
    if not shown_any:
        raise SystemExit(f"{args.data}: no manifest-listed highway episodes (long, short, tiny, dagger-*)")


if __name__ == "__main__":
    main()
