"""``manyhands serve``: the browser console (any phone or laptop camera, the operator view in a web page)."""

from __future__ import annotations

import argparse
import ipaddress
import logging
import sys
from pathlib import Path

from manyhands.cli.teleop import TASKS


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``serve`` command."""
    p = subparsers.add_parser("serve", help="teleoperate from a browser: a phone as the camera, the view in a page")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; 0.0.0.0 for a phone on the network: https)")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--task", choices=TASKS, default="relocate")
    p.add_argument("--object", help="relocate: tomato_soup_can | potted_meat_can | mustard_bottle")
    p.add_argument("--hand", choices=("any", "Right", "Left"), default="any", help="which of your hands to follow")
    p.add_argument("--out", type=Path, default=Path("demos"), help="folder for calibration.json and the episodes")
    p.add_argument("--seed", type=int, default=0, help="first scene seed")
    p.add_argument("--hand-model", type=Path, help="a MediaPipe hand_landmarker.task (default: the cached one)")
    p.add_argument("--no-qr", action="store_true", help="do not draw the QR code of the camera page")
    p.set_defaults(func=_serve)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _serve(args: argparse.Namespace) -> int:
    import asyncio

    from manyhands.perception.hand_model_file import resolve_hand_model
    from manyhands.teleop.tasks import env_id_and_kwargs
    from manyhands.web.controller import ConsoleConfig, make_detector
    from manyhands.web.server import ServerOptions, WebConsole
    from manyhands.web.tls import ensure_certificate, local_addresses, server_ssl_context

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    _, kwargs = env_id_and_kwargs(args.task, args.object)  # checks the task and object before anything starts
    model = resolve_hand_model(args.hand_model)
    options = ServerOptions(host=args.host, port=args.port)
    lan = [] if _is_loopback(args.host) else (local_addresses() if args.host in ("0.0.0.0", "::") else [args.host])
    if not _is_loopback(args.host):
        # Browsers grant the camera only to https pages (or localhost): a self-signed certificate, cached.
        cert, key = ensure_certificate(addresses=lan)
        options.ssl_context = server_ssl_context(cert, key)
    config = ConsoleConfig(task=args.task, object=kwargs.get("object"), hand=args.hand)
    console = WebConsole(args.out, config, options, detector_factory=lambda hand: make_detector(model, hand),
                         seed=args.seed)
    hosts = lan or ["127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host]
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
        asyncio.run(console.serve())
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
