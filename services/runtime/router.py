"""A Zenoh router in its own process (zenoh's router mode from Python), for `fsd up` and tests.

    python -m services.runtime.router --listen tcp/127.0.0.1:7447 [--config deploy/zenoh/router.json5]
"""

from __future__ import annotations

import argparse
import threading

from services.runtime import zsession
from services.runtime.node import install_stop_signals


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--listen", action="append", help="endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    ap.add_argument("--config", help="json5 router config (auth, ACL); scouting is forced off")
    args = ap.parse_args(argv)
    stop = threading.Event()
    install_stop_signals(stop)
    session = zsession.open_router(args.listen or [zsession.DEFAULT_ENDPOINT], config_file=args.config)
    print(f"zenoh router listening on {', '.join(args.listen or [zsession.DEFAULT_ENDPOINT])}", flush=True)
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
