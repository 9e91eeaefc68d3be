"""Every role process starts and ends here: logging, signals, the Zenoh session of its role, its
loop, the session's close.

The design in full: docs/design/deploy.roles.md.
"""

from __future__ import annotations

import argparse
import logging
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

from mvd.config import RunConfig, camera_set_name, load_config_file, train_cameras
from runtime.process import (
    EXIT_NO_READABLE_CHECKPOINT,
    EXIT_STOPPED,
    exit_without_final_gc,
    setup_logging,
    stop_on_signals,
)

if TYPE_CHECKING:
    from protocol.keys import Role

T = TypeVar("T")
Body = Callable[[Any, threading.Event], T]
"""A role's loop on an open transport, stopped by the event (SIGINT/SIGTERM)."""


def run_role(
    cfg: RunConfig,
    role: Role,
    log_name: str,
    body: Body[T],
    *,
    access: str | None = None,
    process_id: str | None = None,
    on_open_error: Callable[[RuntimeError], None] | None = None,
) -> T:
    """Set up logging as `log_name`, stop on signals, open `role`'s session of the run's
    network (`protocol.session.open_transport`), run `body`, close the session.
    `on_open_error`: what a command does when the session cannot open (it raises; default:
    the error propagates). A stop signal while a client waits for the learner exits with
    `EXIT_STOPPED`."""
    from protocol.session import SessionStoppedError, open_transport

    setup_logging(log_name)
    stop = stop_on_signals()
    try:
        transport = open_transport(
            cfg.network, role, access=access, process_id=process_id, stop=stop
        )
    except SessionStoppedError as e:  # a signal while it waited for the learner: nothing to close
        logging.getLogger("mvd").info("%s", e)
        raise SystemExit(EXIT_STOPPED) from None
    except RuntimeError as e:
        if on_open_error is None:
            raise
        on_open_error(e)
        raise
    try:
        return body(transport, stop)
    finally:
        transport.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.roles")
    ap.add_argument("role", choices=("learner", "actor", "evaluator"))
    ap.add_argument("--config", required=True, help="resolved RunConfig JSON")
    ap.add_argument("--index", type=int, default=0, help="actor index")
    ap.add_argument("--incarnation", type=int, default=0, help="actor: restarts so far")
    ap.add_argument("--cameras", default="", help="evaluator: cameras, comma separated")
    ap.add_argument("--no-resume", action="store_true", help="learner: ignore checkpoints")
    ap.add_argument(
        "--fresh", action="store_true", help="learner: start over when no checkpoint reads"
    )
    ap.add_argument(
        "--access",
        default=None,
        help="the run's access folder (default: $MVD_ACCESS_DIR, unset: none)",
    )
    args = ap.parse_args(argv)
    cfg = RunConfig.from_dict(load_config_file(args.config))
    if args.role == "learner":
        return _learner(cfg, args)
    if args.role == "actor":
        from actors.actor import actor_id
        from actors.worker import run_actor

        def actor(transport: Any, stop: threading.Event) -> Any:
            return run_actor(cfg, args.index, transport, stop, incarnation=args.incarnation)

        run_role(
            cfg,
            "actor",
            f"actor{args.index}",
            actor,
            access=args.access,
            process_id=actor_id(args.index),
        )
        return 0
    from actors.worker import run_evaluator

    cams = tuple(c for c in args.cameras.split(",") if c)

    def evaluator(transport: Any, stop: threading.Event) -> Any:
        return run_evaluator(cfg, cams, transport, stop)

    name = f"eval-{camera_set_name(cams, train_cameras(cfg))}"  # as its log file and eval.csv
    run_role(cfg, "evaluator", name, evaluator, access=args.access)
    return 0


def _learner(cfg: RunConfig, args: argparse.Namespace) -> int:
    from learner.worker import run_learner
    from mvd.checkpoint import NoReadableCheckpointError

    def learner(transport: Any, stop: threading.Event) -> Any:
        return run_learner(cfg, transport, stop, resume=not args.no_resume, fresh=args.fresh)

    log = logging.getLogger("mvd.learner")
    try:
        run_role(cfg, "learner", "learner", learner, access=args.access)
    except NoReadableCheckpointError as e:
        log.error("%s", e)
        return EXIT_NO_READABLE_CHECKPOINT
    log.info("learner stopped")
    return 0


if __name__ == "__main__":
    exit_without_final_gc()
    raise SystemExit(main())
