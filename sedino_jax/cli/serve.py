"""`sedino serve policy --checkpoint RUN`: a trained policy over openpi's websocket protocol."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("serve", help="serve a trained policy over openpi's websocket protocol",
                                   description="Serve models to other processes: policy")
    sub = parser.add_subparsers(dest="family", metavar="WHAT", required=True)
    p = sub.add_parser(
        "policy", help="serve a `sedino train policy` checkpoint to openpi clients",
        description="Serve a trained policy over openpi's websocket protocol (msgpack-numpy): metadata on "
        "connect, then observation/image, observation/wrist_image, observation/state and prompt in, "
        '{"actions": (H, 5)} out; a leading batch axis is answered in one jitted call. openpi-client\'s '
        "WebsocketClientPolicy and `sedino eval policy --remote` speak it.")
    p.add_argument("--checkpoint", required=True, metavar="RUN",
                   help="`sedino train policy` output (OUT or OUT/policy)")
    p.add_argument("--host", default="0.0.0.0", help="address to listen on (default 0.0.0.0: all)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000; 0 picks a free one)")
    p.add_argument("--warm-up", default="1", metavar="B,...",
                   help="batch sizes to compile before the first client (default 1; '' for none)")
    p.add_argument("--dinov2", metavar="CKPT", help="replace the DINOv2 checkpoint recorded in RUN")
    p.add_argument("--clip", metavar="CKPT", help="replace the CLIP checkpoint recorded in RUN")
    p.add_argument("--aligner", metavar="CKPT", help="replace the aligner checkpoint recorded in RUN")
    p.set_defaults(func=_serve_policy)


def _serve_policy(args: argparse.Namespace) -> int:
    from sedino_jax.errors import SedinoError
    from sedino_jax.policies.server import PolicyServer, load_served_policy, warm_up

    if not 0 <= args.port <= 65535:
        raise SedinoError(f"--port must be in 0..65535, got {args.port}")
    try:
        sizes = tuple(int(b) for b in args.warm_up.split(",") if b.strip())
    except ValueError:
        raise SedinoError(f"--warm-up must be comma-separated batch sizes, got {args.warm_up!r}") from None
    policy = load_served_policy(args.checkpoint, dinov2=args.dinov2, clip=args.clip, aligner=args.aligner)
    warm_up(policy, sizes)
    server = PolicyServer(policy, args.host, args.port)

    def announce():
        server._ready.wait()
        meta = policy.metadata()
        print(f"serving {meta['policy']} (horizon {meta['action_horizon']}, cameras {meta['cameras']}, "
              f"{meta['image_size']}px) on ws://{args.host}:{server.port}", flush=True)

    import threading

    threading.Thread(target=announce, daemon=True).start()
    server.serve_forever()
    return 0
