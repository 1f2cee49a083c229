"""``manyhands envs``: list the task environments, render a reset scene as a picture or a video."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from manyhands.errors import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``envs`` command group."""
    envs = subparsers.add_parser("envs", help="task environments: list, render")
    sub = envs.add_subparsers(dest="envs_command", required=True)

    p = sub.add_parser("list", help="the registered Gymnasium ids with their keyword arguments")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--all", action="store_true", help="also the keyword arguments every env takes")
    p.set_defaults(func=_list)

    p = sub.add_parser("render", help="a picture (.png) or a short video (.mp4) of a reset scene")
    p.add_argument("id", help="env id, e.g. manyhands/Relocate-v0 (the manyhands/ prefix may be left out)")
    p.add_argument("--hand", default="customized", help="a name from `manyhands hands list`")
    p.add_argument("--object", help="relocated object (Relocate only)")
    p.add_argument("--ycb-root", type=Path,
                   help="real YCB meshes from this directory (Relocate, FlipMug; default $MANYHANDS_YCB_ROOT)")
    p.add_argument("--seed", type=int, default=0, help="reset seed")
    p.add_argument("--out", type=Path, required=True, help="FILE.png (one frame) or FILE.mp4 (a video)")
    p.add_argument("--steps", type=int, default=100, help="video length in control steps")
    p.add_argument("--actions", choices=("random", "zero"), default="random", help="actions of the video")
    p.add_argument("--camera", default="operator", help="operator, side or top")
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=360)
    p.set_defaults(func=_render)


def _list(args: argparse.Namespace) -> int:
    from manyhands.sim.object_library import object_names
    from manyhands.sim.registration import COMMON_KWARGS, ENVS

    added = tuple(object_names())  # `manyhands objects add`: Relocate takes them as --object too

    def values_of(name: str, values: object) -> object:
        if name == "object" and isinstance(values, tuple | list):
            return (*values, *(n for n in added if n not in values))
        return values

    rows = [
        {
            "id": e.id,
            "description": e.description,
            "max_episode_steps": e.max_episode_steps,
            "kwargs": {name: {"default": default, "values": values_of(name, values)}
                       for name, (default, values) in e.kwargs.items()},
        }
        for e in ENVS
    ]
    if args.json:
        out = {"envs": rows}
        if args.all:
            out["common_kwargs"] = COMMON_KWARGS
        print(json.dumps(out, indent=2, default=str))
        return 0
    for row in rows:
        print(f"{row['id']}  ({row['max_episode_steps']} steps) -- {row['description']}")
        for name, kw in row["kwargs"].items():
            values = kw["values"]
            shown = ", ".join(values) if isinstance(values, tuple | list) else values
            print(f"    {name}={kw['default']!r}  [{shown}]")
    if args.all:
        print("every env also takes:")
        for name, value in COMMON_KWARGS.items():
            print(f"    {name}  [{value}]")
    return 0


# Longest video `envs render` writes, in control steps (the longest episode is 250).
MAX_STEPS = 10_000


def _render(args: argparse.Namespace) -> int:
    from manyhands.files import atomic_output
    from manyhands.sim.registration import make_env
    from manyhands.sim.rendering import check_image_size, choose_gl_backend
    from manyhands.sim.ycb import ycb_root_option

    suffix = args.out.suffix.lower()
    if suffix not in (".png", ".mp4"):
        raise UserError(f"--out must end in .png or .mp4, got {args.out}")
    if args.out.is_dir():
        raise UserError(f"--out {args.out} is a folder; give a file name")
    check_image_size(args.width, args.height)
    if not 0 <= args.steps <= MAX_STEPS:
        raise UserError(f"--steps must be from 0 to {MAX_STEPS}, got {args.steps}")
    choose_gl_backend()  # before MuJoCo is imported: it reads MUJOCO_GL once
    import imageio.v2 as imageio

    kwargs = {"hand": args.hand, "render_mode": "rgb_array", "render_width": args.width,
              "render_height": args.height, "render_camera": args.camera}
    if args.object is not None:
        kwargs["object"] = args.object
    ycb_root = ycb_root_option(args.ycb_root, applies=_has_ycb_mesh(args.id, args.object))
    if ycb_root is not None:
        kwargs["ycb_root"] = ycb_root
    env = make_env(args.id, **kwargs)
    try:
        env.reset(seed=args.seed)
        with atomic_output(args.out) as tmp:
            if suffix == ".png":
                imageio.imwrite(tmp, env.render())
            else:
                env.action_space.seed(args.seed)
                frames = [env.render()]
                for _ in range(args.steps):
                    action = env.action_space.sample() if args.actions == "random" else 0 * env.action_space.sample()
                    _, _, terminated, truncated, _ = env.step(action)
                    frames.append(env.render())
                    if terminated or truncated:
                        break
                imageio.mimwrite(tmp, frames, fps=env.metadata["render_fps"], macro_block_size=8)
    finally:
        env.close()
    print(args.out)
    return 0


def _has_ycb_mesh(env_id: str, object_name: str | None) -> bool:
    """Whether the scene's object has a YCB mesh (so ``$MANYHANDS_YCB_ROOT`` applies)."""
    from manyhands.sim.objects import OBJECTS
    from manyhands.sim.registration import env_kwarg_names, resolve_env_id

    resolved = resolve_env_id(env_id)
    if "ycb_root" not in (env_kwarg_names(resolved) or set()):
        return False
    return object_name is None or bool(getattr(OBJECTS.get(object_name), "ycb_id", ""))
