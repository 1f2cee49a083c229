"""``manyhands hands``: list, inspect, build and render robot hands."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from manyhands.errors import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``hands`` command group."""
    hands = subparsers.add_parser("hands", help="robot hands: list, info, build-custom, render, add")
    sub = hands.add_subparsers(dest="hands_command", required=True)

    p = sub.add_parser("list", help="names of the registered hands, one a line")
    p.set_defaults(func=_list)

    p = sub.add_parser("info", help="a hand's fingers, joints, actuators and keypoints")
    p.add_argument("name")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_info)

    p = sub.add_parser("build-custom", help="build a customized hand from an operator shape")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--seed", type=int, help="draw a random operator shape from this seed")
    group.add_argument("--shape", type=Path, help="a shape.json written by calibration or build-custom")
    p.add_argument("--out", type=Path, required=True, help="folder for hand.xml and shape.json")
    p.add_argument("--render", action="store_true", help="also write hand.png")
    p.set_defaults(func=_build_custom)

    p = sub.add_parser("render", help="an offscreen picture of a hand")
    p.add_argument("name")
    p.add_argument("--out", type=Path, required=True, help="PNG file")
    p.add_argument("--seed", type=int, help="customized hand only: operator shape seed")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.set_defaults(func=_render)

    p = sub.add_parser("add", help="check a hand YAML (MJCF/URDF + keypoints) and show what it defines")
    p.add_argument("yaml", type=Path)
    p.set_defaults(func=_add)


def _list(args: argparse.Namespace) -> int:
    from manyhands.robots.registry import list_hands

    for name in list_hands():
        print(name)
    return 0


def _info(args: argparse.Namespace) -> int:
    from manyhands.robots.registry import build_hand

    info = build_hand(args.name).info()
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        for key, value in info.items():
            print(f"{key}: {value}")
    return 0


def _build_custom(args: argparse.Namespace) -> int:
    from manyhands.files import atomic_output, removed_if_left_empty
    from manyhands.hand.shape import HandShape
    from manyhands.robots.customized import build_customized_hand

    if args.shape is not None:
        shape = HandShape.load(args.shape)
    elif args.seed is not None:
        shape = HandShape.random(args.seed)
    else:
        shape = HandShape()
    hand = build_customized_hand(shape)
    hand.compile()  # fail here, not in a user's loader, if the model is invalid
    image = _render_image(hand) if args.render else None  # a failed render writes nothing
    with removed_if_left_empty(args.out) as out:
        with atomic_output(out / "hand.xml") as tmp:
            tmp.write_text(hand.spec.to_xml())
        with atomic_output(out / "shape.json") as tmp:
            shape.save(tmp)
        if image is not None:
            _write_png(out / "hand.png", image)
    print(json.dumps({"hand_xml": str(args.out / "hand.xml"), "shape": shape.to_dict()}, indent=2))
    return 0


def _render(args: argparse.Namespace) -> int:
    from manyhands.robots.registry import build_hand
    from manyhands.sim.rendering import check_image_size

    kwargs = {"seed": args.seed} if args.seed is not None else {}
    if kwargs and args.name != "customized":
        raise UserError("--seed applies to the customized hand only")
    if args.out.suffix.lower() != ".png":
        raise UserError(f"--out must end in .png, got {args.out}")
    check_image_size(args.width, args.height)
    _write_png(args.out, _render_image(build_hand(args.name, **kwargs), args.width, args.height))
    print(args.out)
    return 0


def _add(args: argparse.Namespace) -> int:
    from manyhands.robots.from_yaml import build_from_config, load_hand_config

    hand = build_from_config(load_hand_config(args.yaml))
    hand.compile()
    print(json.dumps(hand.info(), indent=2))
    return 0


def _render_image(hand, width: int = 640, height: int = 480):
    """An RGB picture of ``hand`` (the GL backend is chosen inside render_hand)."""
    from manyhands.robots.render import render_hand

    return render_hand(hand, width, height)


def _write_png(path: Path, image) -> None:
    import imageio.v3 as iio

    from manyhands.files import atomic_output

    with atomic_output(path) as tmp:
        iio.imwrite(tmp, image)
