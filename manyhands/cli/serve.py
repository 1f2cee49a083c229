"""``manyhands serve``: the browser console (any phone or laptop camera, the operator view in a web page)."""

from __future__ import annotations

import argparse
import ipaddress
import logging
import sys
from pathlib import Path

from manyhands.cli.teleop import TASKS
from manyhands.errors import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``serve`` command."""
    p = subparsers.add_parser("serve", help="teleoperate from a browser: a phone as the camera, the view in a page")
    p.add_argument("--host", type=parse_host, default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; 0.0.0.0 for a phone on the network: https; "
                        "the token in the printed address is required either way)")
    p.add_argument("--port", type=parse_port, default=8765, help="port to listen on (0: any free one; default 8765)")
    p.add_argument("--task", choices=TASKS, default="relocate")
    p.add_argument("--object", help="relocate: tomato_soup_can | potted_meat_can | mustard_bottle")
    p.add_argument("--hand", choices=("any", "Right", "Left"), default="any", help="which of your hands to follow")
    p.add_argument("--out", type=Path, default=Path("demos"), help="folder for calibration.json and the episodes")
    p.add_argument("--seed", type=_seed, default=0, help="first scene seed")
    p.add_argument("--hand-model", type=Path, help="a MediaPipe hand_landmarker.task (default: the cached one)")
    p.add_argument("--no-qr", action="store_true", help="do not draw the QR code of the camera page")
    p.set_defaults(func=_serve)


def parse_port(text: str) -> int:
    """A TCP port, 0 to 65535 (argparse prints the message on one line)."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port {port} is outside 0..65535")
    return port


def _seed(text: str) -> int:
    """A scene seed: a whole number, 0 or more (the scenes' random generators refuse negative seeds)."""
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if seed < 0:
        raise argparse.ArgumentTypeError(f"seed {seed} is negative")
    return seed


def parse_host(text: str) -> str:
    """An address to listen on: an IP address or a host name (whether it is this machine's shows at bind)."""
    host = text.strip()
    if host.startswith("[") and host.endswith("]"):  # an IPv6 address as written in URLs
        host = host[1:-1]
    try:
        return str(ipaddress.ip_address(host))
    except ValueError:
        pass
    labels = host.rstrip(".").split(".")
    if not host or len(host) > 253 or not all(0 < len(x) <= 63 and x.replace("-", "").isalnum() and x.isascii()
                                              for x in labels):
        raise argparse.ArgumentTypeError(f"{text!r} is not an IP address or a host name")
    return host


def _serve(args: argparse.Namespace) -> int:
    import asyncio

    from manyhands.perception.hand_model_file import resolve_hand_model
    from manyhands.teleop.tasks import env_id_and_kwargs
    from manyhands.web.controller import ConsoleConfig, make_detector
    from manyhands.web.guarded import listen_options
    from manyhands.web.server import WebConsole

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    _, kwargs = env_id_and_kwargs(args.task, args.object)  # checks the task and object before anything starts
    if args.out.exists() and not args.out.is_dir():
        raise UserError(f"--out {args.out} is a file, not a folder")
    model = resolve_hand_model(args.hand_model)
    # Beyond loopback: https (browsers grant the camera only to https pages or localhost).
    options, hosts = listen_options(args.host, args.port)
    config = ConsoleConfig(task=args.task, object=kwargs.get("object"), hand=args.hand)
    console = WebConsole(args.out, config, options, detector_factory=lambda hand: make_detector(model, hand),
                         seed=args.seed)

    def listening() -> None:
        # Printed once the port is ours (a port in use is one error line, not addresses that do not work).
        print(f"manyhands console: episodes go to {args.out.resolve()}")
        for host in hosts:
            print(f"  camera page:   {console.url('camera', host)}")
            print(f"  operator page: {console.url('operator', host)}")
        if options.ssl_context is not None:
            print("  The certificate is self-signed: the browser warns once; choose 'Advanced' then 'Proceed' "
                  "(on iOS: 'Show Details', 'visit this website').")
        if not args.no_qr:
            _print_qr(console.url("camera", hosts[0]))
        print("Ctrl-C stops the server (an episode in progress is saved).", flush=True)

    try:
        asyncio.run(console.serve(on_listening=listening))
    except KeyboardInterrupt:
        pass  # serve()'s own shutdown ran as the task was cancelled: the pipeline saved and stopped
    finally:
        console.controller.stop()
    saved = [r for r in console.controller.results if r.get("path")]
    print(f"{len(saved)} episode(s) saved in {args.out}")
    return 0


def _print_qr(url: str) -> None:
    """Draw ``url`` as a QR code in the terminal (to open the camera page on a phone)."""
    try:
        import qrcode
    except ImportError:
        return
    qr = qrcode.QRCode(border=1)
    qr.add_data(url)
    qr.make(fit=True)
    qr.print_ascii(out=sys.stdout, invert=True)
