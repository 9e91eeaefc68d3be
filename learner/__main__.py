"""`python -m learner --config runs/RUN/config.json`: the learner process (spawned by `up`)."""

from __future__ import annotations

import argparse
import logging

from learner.process import open_transport, setup_logging, stop_on_signals
from learner.worker import run_learner
from mvd.config import RunConfig, load_config_file


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m learner")
    ap.add_argument("--config", required=True, help="resolved RunConfig JSON")
    ap.add_argument("--no-resume", action="store_true", help="ignore existing checkpoints")
    args = ap.parse_args(argv)
    cfg = RunConfig.from_dict(load_config_file(args.config))
    setup_logging("learner")
    stop = stop_on_signals()
    transport = open_transport(cfg.network, "learner")
    try:
        run_learner(cfg, transport, stop, resume=not args.no_resume)
    finally:
        transport.close()
    logging.getLogger("mvd.learner").info("learner stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
