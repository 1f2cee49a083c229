"""``manyhands demo``: the pipeline on the embedded default, headless, no camera, no download.

Today it covers what has landed: a seeded random operator's hand shape -> the
customized robot hand built from it (MJCF + picture) -> every library hand rendered.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``demo`` command."""
    p = subparsers.add_parser("demo", help="run the pipeline on the embedded default, headless")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic operator")
    p.add_argument("--quick", action="store_true", help="smallest settings (a few minutes at most)")
    p.set_defaults(func=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    """Run every stage of the demo and write a summary.json into ``args.out``."""
    import imageio.v3 as iio
    from tqdm import tqdm

    from manyhands.hand.shape import HandShape
    from manyhands.robots.customized import build_customized_hand
    from manyhands.robots.registry import build_hand, list_hands
    from manyhands.robots.render import render_hand

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    summary: dict = {"seed": args.seed, "stages": {}}
    start = time.perf_counter()

    shape = HandShape.random(args.seed)
    hand = build_customized_hand(shape)
    model = hand.compile()
    shape.save(out / "operator_shape.json")
    (out / "customized_hand.xml").write_text(hand.spec.to_xml())
    iio.imwrite(out / "customized_hand.png", render_hand(hand))
    summary["stages"]["customized_hand"] = {
        "hand_length_mm": round(1000 * shape.rest_skeleton().hand_length, 1),
        "nq": model.nq,
        "files": ["operator_shape.json", "customized_hand.xml", "customized_hand.png"],
    }

    rendered = {}
    names = [n for n in list_hands() if n != "customized"]
    for name in tqdm(names, desc="render hands", disable=None):
        try:
            iio.imwrite(out / f"hand_{name}.png", render_hand(build_hand(name)))
            rendered[name] = f"hand_{name}.png"
        except (ImportError, ValueError) as exc:  # a hand whose module has not landed
            rendered[name] = f"unavailable: {exc}"
    summary["stages"]["hand_library"] = rendered
    summary["seconds"] = round(time.perf_counter() - start, 2)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0
