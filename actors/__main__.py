"""`python -m actors actor|evaluator --config runs/RUN/config.json ...`: role processes."""

from __future__ import annotations

import argparse

from actors.actor import actor_id
from actors.worker import run_actor, run_evaluator
from mvd.config import RunConfig, load_config_file
from mvd.process import setup_logging, stop_on_signals
from protocol.session import open_transport


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m actors")
    ap.add_argument("role", choices=("actor", "evaluator"))
    ap.add_argument("--config", required=True, help="resolved RunConfig JSON")
    ap.add_argument("--index", type=int, default=0, help="actor index")
    ap.add_argument("--cameras", default="", help="evaluator: cameras, comma separated")
    ap.add_argument("--incarnation", type=int, default=0, help="actor: restarts so far")
    ap.add_argument(
        "--access",
        default=None,
        help="the run's access folder (default: $MVD_ACCESS_DIR, unset: none)",
    )
    args = ap.parse_args(argv)
    cfg = RunConfig.from_dict(load_config_file(args.config))
    cams = tuple(c for c in args.cameras.split(",") if c)
    setup_logging(f"actor{args.index}" if args.role == "actor" else f"eval-{'+'.join(cams)}")
    stop = stop_on_signals()
    transport = open_transport(
        cfg.network, args.role, access=args.access, process_id=actor_id(args.index)
    )
    try:
        if args.role == "actor":
            run_actor(cfg, args.index, transport, stop, incarnation=args.incarnation)
        else:
            run_evaluator(cfg, cams, transport, stop)
    finally:
        transport.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
