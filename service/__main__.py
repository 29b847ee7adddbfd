"""``python -m service [--host 127.0.0.1] [--port 8000]``: serve the model in DIFFREG_MODEL_DIR."""
from __future__ import annotations

import argparse
import os


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m service", description=__doc__)
    ap.add_argument("--host", default=os.environ.get("DIFFREG_HOST", "127.0.0.1"))
    ap.add_argument("--port", type=int, default=int(os.environ.get("DIFFREG_PORT", "8000")))
    ap.add_argument("--model-dir", help="overrides DIFFREG_MODEL_DIR")
    args = ap.parse_args()
    if args.model_dir:
        os.environ["DIFFREG_MODEL_DIR"] = args.model_dir
    import signal
    import sys

    import uvicorn

    # uvicorn drains in-flight requests on SIGTERM, then re-raises the signal to the handler that was there
    # before it: make that a clean exit, so orchestrators see status 0 after a graceful stop
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))

    uvicorn.run("service.main:create_app", factory=True, host=args.host, port=args.port,
                timeout_graceful_shutdown=30, access_log=False)


if __name__ == "__main__":
    main()
