"""The image's HEALTHCHECK: exit 0 when the server's /healthz answers 200 on loopback."""

from __future__ import annotations

import os
import sys
import urllib.request

TIMEOUT_S = 4.0


def main() -> int:
    url = f"http://127.0.0.1:{int(os.environ.get('EXOTUNE_PORT', '8000'))}/healthz"
    # No proxy, whatever the environment says: this asks the server in this container.
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(url, timeout=TIMEOUT_S) as response:
            status = response.status
    except OSError as exc:  # refused, timed out, or an HTTP error status
        print(f"unhealthy: {url}: {exc}", file=sys.stderr)
        return 1
    return 0 if status == 200 else 1


if __name__ == "__main__":
    sys.exit(main())
