"""`python -m learner --config runs/RUN/config.json`: the learner process (spawned by `up`)."""

from __future__ import annotations

import argparse
import logging

from learner.worker import run_learner
from mvd.checkpoint import NoReadableCheckpointError
from mvd.config import RunConfig, load_config_file
from mvd.process import EXIT_NO_READABLE_CHECKPOINT, setup_logging, stop_on_signals
from protocol.session import open_transport


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m learner")
    ap.add_argument("--config", required=True, help="resolved RunConfig JSON")
    ap.add_argument("--no-resume", action="store_true", help="ignore existing checkpoints")
    ap.add_argument(
        "--fresh", action="store_true", help="start over when no checkpoint of the run reads"
    )
    args = ap.parse_args(argv)
    cfg = RunConfig.from_dict(load_config_file(args.config))
    setup_logging("learner")
    stop = stop_on_signals()
    transport = open_transport(cfg.network, "learner")
    try:
        run_learner(cfg, transport, stop, resume=not args.no_resume, fresh=args.fresh)
    except NoReadableCheckpointError as e:
        logging.getLogger("mvd.learner").error("%s", e)
        return EXIT_NO_READABLE_CHECKPOINT
    finally:
        transport.close()
    logging.getLogger("mvd.learner").info("learner stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
